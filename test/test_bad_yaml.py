"""Issue 13 §2, config and grid YAML: a campaign of mutated files generated from the valid
ones (every key deleted, every value replaced by values of other types, huge, negative and
non-finite numbers, list elements likewise, garbage bytes at seeded random offsets,
truncations, duplicated lines, non-UTF-8 encodings). Each file is loaded in-process and
must be either accepted, with every value within its declared range, or refused with a
one-line ConfigError/GridError naming the file; anything else fails. A few real
``ros2 run`` checks show the one line and exit 2 reach the user, with nothing written."""
import math
import random
import time
from pathlib import Path

import yaml

from rl_agent import config as configs
from rl_agent.analysis import experiment

ROOT = Path(__file__).resolve().parent.parent
CONFIG_FILES = sorted((ROOT / "config").glob("*.yaml"))
OTHER_VALUES = ["text", True, None, [1, 2], {"a": 1}, 0, -1, -1.5, 1e308, 10**30, 10**400,
                float("nan"), -float("inf")]
ALWAYS_REFUSED = [None, {"a": 1}, 1e308, 10**30, 10**400, float("nan"),
                  -float("inf")]        # for every key of a config: no key has such a value
YAML_NOISE = ":-[]{}#&*!|>'\"%@`,?\n\t 0123456789.eEabc"
SEED = 13
GRID = {"out": "grid", "algorithms": ["trpo", "ppo"], "intrinsic": ["none", "prediction_error"],
        "tasks": ["CartpoleStabShort-v0"], "seeds": [0, 1], "epochs": 3, "parallel": 2,
        "plants": 2, "train": {"episodes_per_update": 2, "intrinsic_scale": 0.5},
        "config": {"trpo": {"delta": 0.02}, "ppo": {"eps_ppo": 0.1}}}
TYPES = {"int": int, "float": float, "str": str, "bool": bool}


def _dump(data):
    return yaml.safe_dump(data, sort_keys=False).encode()


def _value_mutations(data):
    """(what, data) with each key deleted and each value (and the last element of a list
    value) replaced by each of OTHER_VALUES."""
    for key in data:
        yield f"delete {key}", {k: v for k, v in data.items() if k != key}
        for other in OTHER_VALUES:
            yield f"{key}={other!r:.20}", {**data, key: other}
            if isinstance(data[key], list):
                last = len(data[key]) - 1
                yield f"{key}[{last}]={other!r:.20}", {**data, key: data[key][:-1] + [other]}


def _byte_mutations(text, rng, count=20):
    """(what, bytes): garbage inserted at random offsets (raw bytes, or characters that
    mean something to YAML), truncations, each line doubled, other encodings."""
    for i in range(count):
        at = rng.randrange(len(text) + 1)
        if i % 2:
            noise = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        else:
            noise = "".join(rng.choice(YAML_NOISE) for _ in range(rng.randint(1, 8))).encode()
        yield f"garbage {noise!r} at {at}", text[:at] + noise + text[at:]
    for _ in range(count // 3):
        at = rng.randrange(len(text))
        yield f"truncated at {at}", text[:at]
    lines = text.splitlines(keepends=True)
    for i, line in enumerate(lines):
        if line.strip() and not line.lstrip().startswith(b"#"):
            yield f"line {i + 1} doubled", b"".join(lines[:i + 1] + lines[i:])
    yield "latin-1", text.decode().replace("a", "é").encode("latin-1")
    yield "utf-16", text.decode().encode("utf-16")
    yield "0xff inside", text[:len(text) // 2] + b"\xff\xfe" + text[len(text) // 2:]


def _within(spec, value):
    """True when ``value`` is of the key's type and within its declared range."""
    items = value if spec.length else [value]
    if spec.length and not spec.length[0] <= len(items) <= spec.length[1]:
        return False
    for item in items:
        if type(item) is not TYPES[spec.element]:
            return False
        if spec.choices and item not in spec.choices:
            return False
        if spec.minimum is not None and not (
                math.isfinite(item) and spec.minimum <= item <= spec.maximum
                and not (spec.exclusive_minimum and item == spec.minimum)
                and not (spec.exclusive_maximum and item == spec.maximum)):
            return False
    return True


class Campaign:
    """Counts of accepted and refused files, and what went wrong (never anything)."""

    def __init__(self, directory):
        self.directory = directory
        self.accepted = self.refused = 0
        self.problems = []
        self.refused_what = set()

    def run(self, what, content, load, error_type, check_accepted):
        path = self.directory / f"case{self.accepted + self.refused + len(self.problems)}.yaml"
        path.write_bytes(content)
        try:
            result = load(str(path))
        except error_type as error:
            message = str(error)
            if "\n" in message or str(path) not in message:
                self.problems.append(f"{what}: not one line naming the file: {message!r}")
            else:
                self.refused += 1
                self.refused_what.add(what)
            return
        except Exception as error:      # the campaign's point: nothing else, ever
            self.problems.append(f"{what}: {type(error).__name__}: {error}")
            return
        problem = check_accepted(result)
        if problem:
            self.problems.append(f"{what}: accepted with {problem}")
        else:
            self.accepted += 1


def _config_accepted(config):
    bad = [k for k, v in config.items() if k != "name" and not _within(configs.SCHEMA[k], v)]
    return f"{bad[0]}={config[bad[0]]!r} out of range" if bad else ""


def _grid_accepted(grid):
    specs = experiment.SPECS
    for name, params in experiment.combinations(grid):
        for key, value in params.items():
            if key in specs:
                specs[key].check(value)          # raises (a problem) when out of range
            elif key in configs.SCHEMA and not _within(configs.SCHEMA[key], value):
                return f"run {name}: {key}={value!r} out of range"
    if not all(1 <= grid[k] <= experiment.COUNTS_MAX.get(k, math.inf)
               for k in ("epochs", "parallel", "plants")):
        return "a count out of range"
    return ""


def test_every_config_key_has_a_range_and_a_valid_default():
    for key, spec in configs.SCHEMA.items():
        assert spec.choices or spec.kind == "bool" or (
            spec.minimum is not None and spec.maximum is not None), key
        if spec.default is not None:
            assert _within(spec, spec.default), key
    assert configs.SCHEMA["gamma"].valid_values() == "a number in (0, 1]"
    assert configs.SCHEMA["hidden_shape"].valid_values() == \
        "a list of integers (1 to 8 of them), each in [1, 4096]"


def test_mutated_config_files_are_accepted_within_range_or_refused_in_one_line(tmp_path):
    start = time.monotonic()
    rng = random.Random(SEED)
    campaign = Campaign(tmp_path)
    always_refused = []
    for file in CONFIG_FILES:
        for name, block in configs.read_blocks(str(file)).items():
            for what, data in _value_mutations(block):
                what = f"{name}: {what}"
                campaign.run(what, _dump({name: data}), configs.load, configs.ConfigError,
                             _config_accepted)
                if what.split("=")[-1] in {f"{v!r:.20}" for v in ALWAYS_REFUSED}:
                    always_refused.append(what)
            text = _dump({name: block})
            for what, content in _byte_mutations(text, rng):
                campaign.run(f"{name}: {what}", content, configs.load, configs.ConfigError,
                             _config_accepted)
            campaign.run(f"{name}: unknown key", text + b"  gamma_: 0.9\n", configs.load,
                         configs.ConfigError, _config_accepted)
    seconds = time.monotonic() - start
    print(f"\nconfig campaign: {campaign.accepted + campaign.refused} files, "
          f"{campaign.accepted} accepted, {campaign.refused} refused, {seconds:.1f} s")
    assert not campaign.problems, "\n".join(campaign.problems[:20])
    assert set(always_refused) <= campaign.refused_what
    assert campaign.accepted > 50 and campaign.refused > 500    # both outcomes exercised


def test_mutated_grid_files_are_accepted_within_range_or_refused_in_one_line(tmp_path):
    start = time.monotonic()
    rng = random.Random(SEED)
    campaign = Campaign(tmp_path)
    mutations = list(_value_mutations(GRID))
    for section in ("train", "config"):
        for what, data in _value_mutations(GRID[section]):
            mutations.append((f"{section}: {what}", {**GRID, section: data}))
    for algo, overrides in GRID["config"].items():
        for what, data in _value_mutations(overrides):
            mutations.append((f"config {algo}: {what}",
                              {**GRID, "config": {**GRID["config"], algo: data}}))
    for key, value in {"seed": 3, "out": "x", "check": True, "bogus": 1, "delta": 0.1,
                       "timeout": 1e6, "l_rate_critic": -1.0}.items():
        mutations.append((f"train {key}", {**GRID, "train": {**GRID["train"], key: value}}))
    for what, data in mutations:
        campaign.run(what, _dump(data), experiment.load_grid, experiment.GridError,
                     _grid_accepted)
    for what, content in _byte_mutations(_dump(GRID), rng, count=30):
        campaign.run(what, content, experiment.load_grid, experiment.GridError, _grid_accepted)
    seconds = time.monotonic() - start
    print(f"\ngrid campaign: {campaign.accepted + campaign.refused} files, "
          f"{campaign.accepted} accepted, {campaign.refused} refused, {seconds:.1f} s")
    assert not campaign.problems, "\n".join(campaign.problems[:20])
    assert {"seeds[1]=-1", "train l_rate_critic", "train seed", "line 5 doubled",
            "config ppo: eps_ppo=nan"} <= campaign.refused_what
    assert campaign.accepted > 10 and campaign.refused > 200
    assert not (tmp_path / "grid").exists()      # loading a grid writes nothing


def test_every_cell_is_checked_at_load_not_only_the_first(tmp_path):
    grid = tmp_path / "grid.yaml"
    grid.write_bytes(_dump({**GRID, "algorithms": ["trpo", "ddpg"], "train": {},
                            "config": {"ddpg": {"batch_size": 100, "replay_storage_size": 50}}}))
    try:
        experiment.load_grid(str(grid))
    except experiment.GridError as error:
        message = str(error)
    assert message == (f"{grid}: run ddpg-none-CartpoleStabShort-v0-seed0: ddpgswingupRARE "
                       "with overrides: key 'batch_size' (100) must be at most "
                       "'replay_storage_size' (50): a smaller buffer never fills a batch")


def test_bad_files_reach_the_user_as_one_line_and_exit_2(ros_launch, tmp_path):
    bad_config = tmp_path / "bad.yaml"
    bad_config.write_bytes(b"mine:\n  algorithm: trpo\n  gamma: 0.9\xff\n")
    bad_grid = tmp_path / "grid.yaml"
    bad_grid.write_bytes(_dump({**GRID, "seeds": [0, 1, 2, -3]}))
    runs = tmp_path / "runs"
    processes = {
        "config": ros_launch("rl_agent", "train", params={
            "config": str(bad_config), "out": str(runs / "a")}),
        "range": ros_launch("rl_agent", "train", params={
            "l_rate_critic": -1.0, "out": str(runs / "b")}),
        "grid": ros_launch("rl_agent", "experiment", str(bad_grid)),
    }
    errors = {}
    for what, process in processes.items():
        assert process.wait(timeout=120) == 2, process.output()
        lines = process.stderr().strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in process.output(), process.output()
        errors[what] = lines[0]
    assert errors["config"] == (f"train: error: {bad_config}: not UTF-8 text (byte 0xff on "
                                "line 3, offset 36); save it as UTF-8")
    assert errors["range"] == ("train: error: trpoSwingup with overrides: key 'l_rate_critic'"
                               " must be a number in (0, 1] (got -1.0)")
    assert errors["grid"].startswith(f"experiment: error: {bad_grid}: seeds: invalid value -3")
    assert not runs.exists() and not (tmp_path / "grid").exists()


def _bound_cases(spec):
    """(value, within its range) at each end of a numeric key's range, exactly and one
    step beyond (for a list key: one element so), generated from the schema."""
    if spec.minimum is None or spec.choices:
        return []
    step = 1 if spec.element == "int" else max(1e-6, 1e-6 * abs(spec.maximum))
    cases = [(spec.minimum, not spec.exclusive_minimum), (spec.minimum - step, False),
             (spec.maximum, not spec.exclusive_maximum), (spec.maximum + step, False)]
    kind = int if spec.element == "int" else float
    cases = [(kind(value), valid) for value, valid in cases]
    if spec.length:
        fewest = spec.length[0]
        return [([value] * fewest, valid) for value, valid in cases]
    return cases


def test_every_numeric_config_key_is_refused_beyond_its_bounds_and_named():
    # generated from configs.SCHEMA: each bound, and one step beyond it, for every
    # algorithm that reads the key, over its thesis config
    checked = 0
    for key, spec in configs.SCHEMA.items():
        for algo in spec.algorithms:
            base = configs.load(configs.DEFAULT_CONFIGS[algo])
            for value, valid in _bound_cases(spec):
                checked += 1
                try:
                    configs.override(base, {key: value})
                except configs.ConfigError as error:
                    # beyond the range: refused naming the key (a value within it may
                    # still meet a rule between keys, e.g. action_space low < high)
                    assert "\n" not in str(error) and (
                        f"key '{key}' must be" in str(error) if not valid
                        else f"key '{key}' must be {spec.valid_values()}" not in str(error)), \
                        (key, value, valid, str(error))
                    continue
                assert valid, f"{algo}: {key} = {value!r} was accepted"
    assert checked > 150
