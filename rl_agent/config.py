"""Algorithm configurations in the thesis's own key names (appendix A), validated.

A config is one named block of a YAML file in ``config/`` (``ppoSwingupNormal3: {…}``).
Loading checks every key and type against :data:`SCHEMA`: an unknown or misspelt key, a
value of the wrong type or outside its choices, or a duplicated key stops with a
:class:`ConfigError` naming the file, the key and what is valid. Keys a block leaves out
take the defaults below; command-line parameters override the file (:func:`override`).
"""
import difflib
import os
from dataclasses import dataclass

import yaml

from intrinsic_reward.nets import ACTIVATIONS
from rl_agent.algorithms.registry import ALGORITHM_CLASSES, OFF_POLICY, ON_POLICY

ALGORITHMS = tuple(ALGORITHM_CLASSES)
ACTIVATION_NAMES = tuple(ACTIVATIONS)
OPTIMIZERS = ("Adam",)
CRITERIA = ("MSE", "clipped")


class ConfigError(ValueError):
    """A configuration that cannot be used, with the file and key it concerns."""


@dataclass(frozen=True)
class Key:
    """One configuration key: its type, default, the algorithms using it, and choices."""

    kind: str            # "int", "float", "str", "floats", "ints", "bool", "float_pair"
    default: object
    algorithms: tuple
    help: str
    choices: tuple = ()


ALL = ALGORITHMS
SCHEMA = {
    "algorithm": Key("str", None, ALL, "which algorithm the block configures", ALGORITHMS),
    "gamma": Key("float", 0.99, ALL, "discount factor γ"),
    "optimizer": Key("str", "Adam", ALL, "optimizer of every network", OPTIMIZERS),
    "action_space": Key("float_pair", [-5.0, 5.0], ("trpo", "ppo", "ddpg"),
                        "[low, high] volts; actions are also clipped to the task's ±5 V"),
    "max_episodes": Key("int", 1500, ALL, "default number of epochs (training iterations)"),
    "step_number": Key("int", 1, ALL, "thesis key kept for fidelity; no effect here"),
    # on-policy (thesis §3.2.3–3.2.4)
    "episodes_per_update": Key("int", 8, ON_POLICY, "whole episodes collected per epoch"),
    "actor_shape": Key("ints", [64, 64], ON_POLICY, "hidden layer sizes of the policy"),
    "critic_shape": Key("ints", [64, 64], ON_POLICY, "hidden layer sizes of the value function"),
    "activation_actor": Key("str", "ReLU", ON_POLICY, "policy hidden activation", ACTIVATION_NAMES),
    "activation_critic": Key("str", "ReLU", ON_POLICY, "value hidden activation", ACTIVATION_NAMES),
    "l_rate_critic": Key("float", 1e-3, ("trpo", "ppo", "ddpg"), "critic / value learning rate"),
    "train_v_iters": Key("int", 80, ON_POLICY, "value-function gradient steps per epoch"),
    "lambda_": Key("float", 0.97, ON_POLICY, "GAE λ (eq. 3.17)"),
    "l2_reg": Key("float", 1e-3, ON_POLICY, "L2 penalty on the value function's weights"),
    "init_log_std": Key("float", 0.0, ON_POLICY, "initial log σ of the Gaussian policy"),
    # TRPO (eq. 3.12–3.15)
    "alpha": Key("float", 0.8, ("trpo",), "backtracking factor α of the line search"),
    "max_j": Key("int", 10, ("trpo",), "line-search steps j tried"),
    "delta": Key("float", 0.01, ("trpo",), "KL bound δ (eq. 3.14)"),
    "damping": Key("float", 0.01, ("trpo",), "damping added to the Fisher-vector product"),
    "cg_iters": Key("int", 10, ("trpo",), "conjugate-gradient iterations"),
    # PPO (eq. 3.18)
    "eps_ppo": Key("float", 0.2, ("ppo",), "clip range ε"),
    "policy_epochs": Key("int", 4, ("ppo",), "passes over the batch per epoch"),
    "mini_batch_size": Key("int", 64, ("ppo",), "samples per policy gradient step"),
    "weight_decay_actor": Key("float", 0.0, ("ppo",), "Adam weight decay of the policy"),
    "l_rate_actor": Key("float", 3e-4, ("ppo", "ddpg"), "policy / actor learning rate"),
    # off-policy (thesis §3.2.1–3.2.2)
    "batch_size": Key("int", 128, OFF_POLICY, "replay samples per update"),
    "replay_storage_size": Key("int", 50000, OFF_POLICY, "replay buffer capacity"),
    "steps_between_updates": Key("int", 10, OFF_POLICY, "environment steps per update"),
    "steps_between_frozen_network_updates": Key("int", 5000, OFF_POLICY,
                                                "steps between hard target-network copies"),
    "activation": Key("str", "Hardtanh", OFF_POLICY, "hidden activation", ACTIVATION_NAMES),
    "hidden_shape": Key("ints", [64, 64], OFF_POLICY, "hidden layer sizes"),
    "epsilon": Key("float", 0.1, ("dqn",), "ε of ε-greedy exploration"),
    "epsilon_decay": Key("float", 1.0, ("dqn",), "ε multiplied by this after every episode"),
    "epsilon_min": Key("float", 0.0, ("dqn",), "lower bound of the decayed ε"),
    "actions": Key("floats", [-5.0, -1.0, 0.0, 1.0, 5.0], ("dqn",), "discrete voltages"),
    "l_rate": Key("float", 1e-3, ("dqn",), "Q-network learning rate"),
    "criterion": Key("str", "MSE", ("dqn",), "loss: MSE or the clipped error of §3.2.1",
                     CRITERIA),
    "double_dqn": Key("bool", False, ("dqn",), "Double-DQN targets"),
    "target_network_update_factor": Key("float", 0.001, ("ddpg",), "soft update τ (eq. 3.10)"),
    "ou_theta": Key("float", 0.15, ("ddpg",), "Ornstein–Uhlenbeck mean reversion θ"),
    "ou_sigma": Key("float", 0.2, ("ddpg",),
                    "Ornstein–Uhlenbeck σ, a fraction of half the action range"),
}


def _check_type(key, spec, value):
    """The value converted to the key's type, or None when it has the wrong type."""
    if spec.kind == "bool":
        return value if isinstance(value, bool) else None
    if spec.kind == "int":
        return value if isinstance(value, int) and not isinstance(value, bool) else None
    if spec.kind == "float":
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        return None
    if spec.kind == "str":
        return value if isinstance(value, str) else None
    if spec.kind in ("floats", "float_pair", "ints"):
        if not isinstance(value, (list, tuple)) or not value:
            return None
        element = "int" if spec.kind == "ints" else "float"
        items = [_check_type(key, Key(element, None, (), ""), v) for v in value]
        if any(v is None for v in items) or (spec.kind == "float_pair" and len(items) != 2):
            return None
        return items
    raise AssertionError(spec.kind)


TYPE_NAMES = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true/false",
              "floats": "a list of numbers", "ints": "a list of integers",
              "float_pair": "a list [low, high] of two numbers"}


def validate(raw, source):
    """A complete config dict (defaults filled in) from a raw mapping; ConfigError naming
    ``source`` and the key otherwise."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a config must be a mapping of keys to values")
    algorithm = raw.get("algorithm")
    if algorithm not in ALGORITHMS:
        raise ConfigError(f"{source}: key 'algorithm' must be one of {', '.join(ALGORITHMS)}"
                          f" (got {algorithm!r})")
    valid = [k for k, spec in SCHEMA.items() if algorithm in spec.algorithms]
    config = {}
    for key, value in raw.items():
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"{source}: unknown key '{key}' for algorithm {algorithm}{hint} "
                              f"(valid keys: {', '.join(valid)})")
        spec = SCHEMA[key]
        checked = _check_type(key, spec, value)
        if checked is None:
            raise ConfigError(f"{source}: key '{key}' must be {TYPE_NAMES[spec.kind]} "
                              f"(got {value!r})")
        if spec.choices and checked not in spec.choices:
            raise ConfigError(f"{source}: key '{key}' must be one of "
                              f"{', '.join(spec.choices)} (got {checked!r})")
        config[key] = checked
    for key in valid:
        config.setdefault(key, SCHEMA[key].default)
    _check_ranges(config, source)
    return config


def _check_ranges(config, source):
    positive = [k for k in ("episodes_per_update", "train_v_iters", "max_j", "cg_iters",
                            "policy_epochs", "mini_batch_size", "batch_size",
                            "replay_storage_size", "steps_between_updates",
                            "steps_between_frozen_network_updates") if k in config]
    for key in positive:
        if config[key] < 1:
            raise ConfigError(f"{source}: key '{key}' must be ≥ 1 (got {config[key]})")
    if not 0.0 < config["gamma"] <= 1.0:
        raise ConfigError(f"{source}: key 'gamma' must be in (0, 1] (got {config['gamma']})")
    low_high = config.get("action_space")
    if low_high and not low_high[0] < low_high[1]:
        raise ConfigError(f"{source}: key 'action_space' must be [low, high] with low < high")


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicated keys instead of silently keeping the last."""


def _construct_mapping(loader, node, deep=False):
    keys = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in keys:
            raise ConfigError(f"duplicated key '{key}' (line {key_node.start_mark.line + 1})")
        keys.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _construct_mapping)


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


def read_blocks(path):
    """All named blocks of one YAML file: {name: raw mapping}."""
    try:
        with open(path, encoding="utf-8") as handle:
            data = yaml.load(handle, Loader=_UniqueKeyLoader)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {error}") from None
    except OSError as error:
        raise ConfigError(f"{path}: cannot read: {error.strerror}") from None
    if not isinstance(data, dict) or not data:
        raise ConfigError(f"{path}: expected named blocks, e.g. 'ppoSwingupNormal3: {{...}}'")
    return data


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


def override(config, overrides, source="command line"):
    """``config`` with ``overrides`` ({key: value}) applied and validated again."""
    raw = {k: v for k, v in config.items() if k != "name"}
    raw.update(overrides)
    return dict(validate(raw, source), name=config.get("name", ""))
