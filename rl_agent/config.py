"""Algorithm configurations in the thesis's own key names (appendix A), validated.

A config is one named block of a YAML file in ``config/`` (``ppoSwingupNormal3: {…}``).
Loading checks every key against :data:`SCHEMA`, where each :class:`Key` declares its
type and valid values (choices, or a range with upper bounds: network sizes, buffer and
batch sizes, iteration counts; learning rates > 0, probabilities in [0, 1]; numbers
finite). An unknown or misspelt key, a value of the wrong type or outside its range, a
duplicated key, a file that is not UTF-8 or not YAML stops with a one-line
:class:`ConfigError` naming the file, the key and what is valid; rules between keys
(:func:`_check_combinations`) likewise. Keys a block leaves out take the defaults below;
command-line parameters override the file (:func:`override`).
"""
import difflib
import math
import os
import re
import sys
from dataclasses import dataclass

import yaml

from cartpole_sim.physics import V19_MAX_VOLTAGE
from intrinsic_reward.nets import ACTIVATIONS
from rl_agent.algorithms.registry import ALGORITHM_CLASSES, OFF_POLICY, ON_POLICY

ALGORITHMS = tuple(ALGORITHM_CLASSES)
ACTIVATION_NAMES = tuple(ACTIVATIONS)
OPTIMIZERS = ("Adam",)
CRITERIA = ("MSE", "clipped")


class ConfigError(ValueError):
    """A configuration that cannot be used, with the file and key it concerns."""


_TYPES = {"int": int, "float": float, "str": str, "bool": bool}
_WORDS = {"int": ("an integer", "integers"), "float": ("a number", "numbers"),
          "str": ("a string", "strings"), "bool": ("true or false", "booleans")}


def _number(value):
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


@dataclass(frozen=True)
class Key:
    """One configuration key: its type, default, the algorithms using it, a description,
    and its valid values: ``choices``, or the range ``minimum`` … ``maximum`` (inclusive
    unless ``exclusive_minimum``/``exclusive_maximum``). A list key (kind ``ints`` or
    ``floats``) has ``length`` = (fewest, most) elements, each within the range."""

    kind: str            # "int", "float", "str", "bool", or lists: "ints", "floats"
    default: object
    algorithms: tuple
    help: str
    choices: tuple = ()
    minimum: float = None
    maximum: float = None
    exclusive_minimum: bool = False
    exclusive_maximum: bool = False
    length: tuple = ()

    @property
    def element(self):
        """The kind of the value, or of each element of a list key."""
        return {"ints": "int", "floats": "float"}.get(self.kind, self.kind)

    def valid_values(self):
        """The valid values in words, e.g. 'a number in (0, 1]' (a finite one)."""
        single, plural = _WORDS[self.element]
        if self.choices:
            words = "one of " + ", ".join(self.choices)
        elif self.minimum is None:
            words = single
        else:
            words = (f"in {'(' if self.exclusive_minimum else '['}{_number(self.minimum)}, "
                     f"{_number(self.maximum)}{')' if self.exclusive_maximum else ']'}")
            words = words if self.length else f"{single} {words}"
        if not self.length:
            return words
        fewest, most = self.length
        count = str(fewest) if fewest == most else f"{fewest} to {most}"
        return f"a list of {plural} ({count} of them), each {words}"

    def check(self, value):
        """The value converted to the key's type (an integer is a number too); ValueError
        when it is not one of :meth:`valid_values`."""
        if not self.length:
            return self._check_one(value)
        if not isinstance(value, (list, tuple)) or \
                not self.length[0] <= len(value) <= self.length[1]:
            raise ValueError(value)
        return [self._check_one(item) for item in value]

    def _check_one(self, value):
        kind = self.element
        if kind == "float" and type(value) is int:
            value = float(value) if abs(value) <= sys.float_info.max else math.inf
        if type(value) is not _TYPES[kind] or (kind == "float" and not math.isfinite(value)):
            raise ValueError(value)
        if self.choices and value not in self.choices:
            raise ValueError(value)
        if self.minimum is not None and (
                value < self.minimum or value > self.maximum
                or (self.exclusive_minimum and value == self.minimum)
                or (self.exclusive_maximum and value == self.maximum)):
            raise ValueError(value)
        return value


# Upper bounds shared by several keys.
LAYERS_MAX = 8               # hidden layers of a network
WIDTH_MAX = 4096             # units of a hidden layer
STEPS_MAX = 10_000_000       # agent steps (buffer capacity, target-copy period)
BATCH_MAX = 100_000          # samples per gradient step
ITERATIONS_MAX = 10_000      # gradient / line-search / CG steps per epoch


def _count(default, algorithms, help, most=ITERATIONS_MAX):
    return Key("int", default, algorithms, help, minimum=1, maximum=most)


def _learning_rate(default, algorithms, help):
    return Key("float", default, algorithms, help, minimum=0.0, maximum=1.0,
               exclusive_minimum=True)


def _fraction(default, algorithms, help):
    return Key("float", default, algorithms, help, minimum=0.0, maximum=1.0)


def _layers(algorithms, help):
    return Key("ints", [64, 64], algorithms, help, minimum=1, maximum=WIDTH_MAX,
               length=(1, LAYERS_MAX))


def _voltages(default, algorithms, help, length):
    return Key("floats", default, algorithms, help, minimum=-V19_MAX_VOLTAGE,
               maximum=V19_MAX_VOLTAGE, length=length)


ALL = ALGORITHMS
TRPO, PPO, DQN, DDPG = ("trpo",), ("ppo",), ("dqn",), ("ddpg",)
SCHEMA = {
    "algorithm": Key("str", None, ALL, "which algorithm the block configures", ALGORITHMS),
    "gamma": Key("float", 0.99, ALL, "discount factor γ", minimum=0.0, maximum=1.0,
                 exclusive_minimum=True),
    "optimizer": Key("str", "Adam", ALL, "optimizer of every network", OPTIMIZERS),
    "action_space": _voltages([-5.0, 5.0], TRPO + PPO + DDPG, "[low, high] volts within the "
                              "amplifier's range; actions are also clipped to the task's ±5 V",
                              (2, 2)),
    "max_episodes": _count(1500, ALL, "default number of epochs (training iterations)",
                           1_000_000),
    "step_number": _count(1, ALL, "thesis key kept for fidelity; no effect here"),
    # on-policy (thesis §3.2.3–3.2.4)
    "episodes_per_update": _count(8, ON_POLICY, "whole episodes collected per epoch"),
    "actor_shape": _layers(ON_POLICY, "hidden layer sizes of the policy"),
    "critic_shape": _layers(ON_POLICY, "hidden layer sizes of the value function"),
    "activation_actor": Key("str", "ReLU", ON_POLICY, "policy hidden activation",
                            ACTIVATION_NAMES),
    "activation_critic": Key("str", "ReLU", ON_POLICY, "value hidden activation",
                             ACTIVATION_NAMES),
    "l_rate_critic": _learning_rate(1e-3, TRPO + PPO + DDPG, "critic / value learning rate"),
    "train_v_iters": _count(80, ON_POLICY, "value-function gradient steps per epoch"),
    "lambda_": _fraction(0.97, ON_POLICY, "GAE λ (eq. 3.17)"),
    "l2_reg": Key("float", 1e-3, ON_POLICY, "L2 penalty on the value function's weights",
                  minimum=0.0, maximum=100.0),
    "init_log_std": Key("float", 0.0, ON_POLICY, "initial log σ of the Gaussian policy",
                        minimum=-10.0, maximum=5.0),
    # TRPO (eq. 3.12–3.15)
    "alpha": Key("float", 0.8, TRPO, "backtracking factor α of the line search",
                 minimum=0.0, maximum=1.0, exclusive_minimum=True, exclusive_maximum=True),
    "max_j": _count(10, TRPO, "line-search steps j tried", 100),
    "delta": Key("float", 0.01, TRPO, "KL bound δ (eq. 3.14)", minimum=0.0, maximum=10.0,
                 exclusive_minimum=True),
    "damping": Key("float", 0.01, TRPO, "damping added to the Fisher-vector product",
                   minimum=0.0, maximum=100.0),
    "cg_iters": _count(10, TRPO, "conjugate-gradient iterations", 1000),
    # PPO (eq. 3.18)
    "eps_ppo": Key("float", 0.2, PPO, "clip range ε", minimum=0.0, maximum=1.0,
                   exclusive_minimum=True, exclusive_maximum=True),
    "policy_epochs": _count(4, PPO, "passes over the batch per epoch", 1000),
    "mini_batch_size": _count(64, PPO, "samples per policy gradient step", BATCH_MAX),
    "weight_decay_actor": _fraction(0.0, PPO, "Adam weight decay of the policy"),
    "l_rate_actor": _learning_rate(3e-4, PPO + DDPG, "policy / actor learning rate"),
    # off-policy (thesis §3.2.1–3.2.2)
    "batch_size": _count(128, OFF_POLICY, "replay samples per update (at most the buffer)",
                         BATCH_MAX),
    "replay_storage_size": _count(50000, OFF_POLICY, "replay buffer capacity", STEPS_MAX),
    "steps_between_updates": _count(10, OFF_POLICY, "environment steps per update",
                                    STEPS_MAX),
    "steps_between_frozen_network_updates": _count(
        5000, OFF_POLICY, "steps between hard target-network copies", STEPS_MAX),
    "activation": Key("str", "Hardtanh", OFF_POLICY, "hidden activation", ACTIVATION_NAMES),
    "hidden_shape": _layers(OFF_POLICY, "hidden layer sizes"),
    "epsilon": _fraction(0.1, DQN, "ε of ε-greedy exploration"),
    "epsilon_decay": _fraction(1.0, DQN, "ε multiplied by this after every episode"),
    "epsilon_min": _fraction(0.0, DQN, "lower bound of the decayed ε (at most ε)"),
    "actions": _voltages([-5.0, -1.0, 0.0, 1.0, 5.0], DQN, "discrete voltages", (2, 64)),
    "l_rate": _learning_rate(1e-3, DQN, "Q-network learning rate"),
    "criterion": Key("str", "MSE", DQN, "loss: MSE or the clipped error of §3.2.1", CRITERIA),
    "double_dqn": Key("bool", False, DQN, "Double-DQN targets"),
    "target_network_update_factor": Key("float", 0.001, DDPG, "soft update τ (eq. 3.10)",
                                        minimum=0.0, maximum=1.0, exclusive_minimum=True),
    "ou_theta": Key("float", 0.15, DDPG, "Ornstein–Uhlenbeck mean reversion θ",
                    minimum=0.0, maximum=10.0, exclusive_minimum=True),
    "ou_sigma": Key("float", 0.2, DDPG,
                    "Ornstein–Uhlenbeck σ, a fraction of half the action range",
                    minimum=0.0, maximum=10.0),
}


def _shown(value, limit=60):
    """``repr(value)`` on one line, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def validate(raw, source):
    """A complete config dict (defaults filled in) from a raw mapping; ConfigError naming
    ``source`` and the key otherwise."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a config must be a mapping of keys to values")
    algorithm = raw.get("algorithm")
    if algorithm not in ALGORITHMS:
        raise ConfigError(f"{source}: key 'algorithm' must be one of {', '.join(ALGORITHMS)}"
                          f" (got {_shown(algorithm)})")
    valid = [k for k, spec in SCHEMA.items() if algorithm in spec.algorithms]
    config = {}
    for key, value in raw.items():
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"{source}: unknown key {_shown(key)} for algorithm {algorithm}"
                              f"{hint} (valid keys: {', '.join(valid)})")
        try:
            config[key] = SCHEMA[key].check(value)
        except ValueError:
            raise ConfigError(f"{source}: key '{key}' must be {SCHEMA[key].valid_values()} "
                              f"(got {_shown(value)})") from None
    for key in valid:
        config.setdefault(key, SCHEMA[key].default)
    _check_combinations(config, source)
    return config


def _check_combinations(config, source):
    """Rules between keys (each key's own range is on its :class:`Key`)."""
    low_high = config.get("action_space")
    if low_high and not low_high[0] < low_high[1]:
        raise ConfigError(f"{source}: key 'action_space' must be [low, high] with low < high "
                          f"(got {low_high})")
    if "replay_storage_size" in config and config["batch_size"] > config["replay_storage_size"]:
        raise ConfigError(f"{source}: key 'batch_size' ({config['batch_size']}) must be at most "
                          f"'replay_storage_size' ({config['replay_storage_size']}): a smaller "
                          "buffer never fills a batch")
    if "epsilon_min" in config and config["epsilon_min"] > config["epsilon"]:
        raise ConfigError(f"{source}: key 'epsilon_min' ({config['epsilon_min']}) must be at "
                          f"most 'epsilon' ({config['epsilon']})")


class _Loader(yaml.SafeLoader):
    """SafeLoader that refuses duplicated keys instead of silently keeping the last, and
    reads ``1e-3`` as a number (YAML 1.2) rather than a string."""


def _construct_mapping(loader, node, deep=False):
    keys = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            duplicated = key in keys
        except TypeError:          # an unhashable key: SafeLoader's own error below
            break
        if duplicated:
            raise ConfigError(f"duplicated key {_shown(key)} (line {key_node.start_mark.line + 1})")
        keys.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                              re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
                              list("-+0123456789"))


def _yaml_problem(error, text):
    """A YAML error of ``text`` on one line: where (line, column) and what."""
    if isinstance(error, yaml.MarkedYAMLError) and error.problem_mark is not None:
        mark = error.problem_mark
        words = " ".join(str(part) for part in (error.context, error.problem) if part)
        where = f"line {mark.line + 1}, column {mark.column + 1}"
    elif isinstance(error, yaml.reader.ReaderError):
        words = f"{error.reason} (character #x{error.character:04x})"
        where = f"line {text.count(chr(10), 0, error.position) + 1}"
    else:
        return " ".join(str(error).split())
    return " ".join(f"{where}: {words}".split())


def read_yaml(path):
    """The data of a YAML file (UTF-8, no duplicated keys, plain data only); a one-line
    ConfigError naming ``path`` and what is wrong otherwise."""
    try:
        with open(path, "rb") as handle:
            data = handle.read()
    except OSError as error:
        raise ConfigError(f"{path}: cannot read: {error.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise ConfigError(f"{path}: not UTF-8 text (byte {data[error.start]:#04x} on line "
                          f"{line}, offset {error.start}); save it as UTF-8") from None
    try:
        return yaml.load(text, Loader=_Loader)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid YAML: nested too deeply") from None
    except (yaml.YAMLError, ValueError) as error:    # ValueError: a date 2024-13-01, a huge int
        raise ConfigError(f"{path}: not valid YAML: {_yaml_problem(error, text)}") from None


def read_blocks(path):
    """All named blocks of one YAML file: {name: raw mapping}."""
    data = read_yaml(path)
    if not isinstance(data, dict) or not data:
        raise ConfigError(f"{path}: expected named blocks, e.g. 'ppoSwingupNormal3: {{...}}'")
    odd = [name for name in data if not isinstance(name, str) or not name.isprintable()]
    if odd:
        raise ConfigError(f"{path}: block name {_shown(odd[0])} must be a printable string")
    return data


def config_dirs():
    """Where named configs are looked up: the source tree's ``config/`` (a checkout or an
    editable install), then the installed ``share/quanser_im/config``."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    dirs = [os.path.join(here, "config")]
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(os.path.join(get_package_share_directory("quanser_im"), "config"))
    except (ImportError, LookupError, ValueError, OSError):
        pass
    return [d for d in dirs if os.path.isdir(d)]


def available_configs():
    """{block name: file} of every named config found in :func:`config_dirs`."""
    found = {}
    for directory in config_dirs():
        for name in sorted(os.listdir(directory)):
            if name.endswith((".yaml", ".yml")):
                path = os.path.join(directory, name)
                for block in read_blocks(path):
                    found.setdefault(block, path)
    return found


def load(name_or_path):
    """The validated config ``name`` (a block of a file in ``config/``), or of a file
    (``path.yaml`` with one block, or ``path.yaml:block``)."""
    path, block = name_or_path, ""
    if ".yaml:" in name_or_path or ".yml:" in name_or_path:
        path, block = name_or_path.rsplit(":", 1)
    if path.endswith((".yaml", ".yml")) or os.sep in path:
        blocks = read_blocks(path)
        if not block:
            if len(blocks) != 1:
                raise ConfigError(f"{path}: holds {len(blocks)} configs "
                                  f"({', '.join(blocks)}); choose one as {path}:NAME")
            block = next(iter(blocks))
        if block not in blocks:
            raise ConfigError(f"{path}: no config '{block}' (has: {', '.join(blocks)})")
        return dict(validate(blocks[block], f"{path}:{block}"), name=block)
    configs = available_configs()
    if name_or_path not in configs:
        raise ConfigError(f"no config named '{name_or_path}' (available: "
                          f"{', '.join(sorted(configs))}; or give a path to a .yaml file)")
    file = configs[name_or_path]
    return dict(validate(read_blocks(file)[name_or_path], f"{file}:{name_or_path}"),
                name=name_or_path)


DEFAULT_CONFIGS = {"trpo": "trpoSwingup", "ppo": "ppoSwingupNormal3",
                   "dqn": "dqnswingupRARE", "ddpg": "ddpgswingupRARE"}


def override(config, overrides, source=None):
    """``config`` with ``overrides`` ({key: value}) applied and validated again; errors
    name ``source`` (default: '<config name> with overrides')."""
    source = source or f"{config.get('name') or 'config'} with overrides"
    raw = {k: v for k, v in config.items() if k != "name"}
    raw.update(overrides)
    return dict(validate(raw, source), name=config.get("name", ""))
