"""The declared seams (typing.Protocol) and the epoch row built by field name."""
import inspect

import pytest

from cartpole_sim import tasks
from cartpole_sim.plant import LocalCartpolePlant, VecPlant
from rl_agent import config as configs
from rl_agent.algorithms.registry import ALGORITHM_CLASSES, OFF_POLICY, ON_POLICY
from rl_agent.intrinsic import INTRINSIC_CHOICES, IntrinsicSource, LocalIntrinsic
from rl_agent.metrics import EPOCH_FIELDS, epoch_row
from rl_agent.trainer import Agent


def test_in_process_plants_are_vec_plants_and_remote_plants_offer_the_same_calls():
    from cartpole_sim.plant_client import RemotePlants
    assert isinstance(LocalCartpolePlant(2), VecPlant)
    assert isinstance(tasks.VecTaskEnv("CartpoleSwingShort-v0", 2).plant, VecPlant)
    for name in ("reset", "advance", "lost_plants", "random_state", "set_random_state"):
        ours = inspect.signature(getattr(RemotePlants, name)).parameters
        declared = inspect.signature(getattr(VecPlant, name)).parameters
        assert list(ours)[:len(declared)] == list(declared), name


@pytest.mark.parametrize("algo", sorted(ALGORITHM_CLASSES))
def test_every_algorithm_is_an_agent(algo):
    config = configs.load(configs.DEFAULT_CONFIGS[algo])
    agent = ALGORITHM_CLASSES[algo](config, 5, 1, seed=0)
    assert isinstance(agent, Agent) and agent.intrinsic is None


def test_intrinsic_sources_and_the_lists_kept_once():
    from rl_agent.intrinsic_ros import RosIntrinsic
    assert isinstance(LocalIntrinsic("surprisal", 5, 1), IntrinsicSource)
    for name in ("set_epoch", "augment", "state_dict", "load_state_dict"):
        assert callable(getattr(RosIntrinsic, name))
    assert INTRINSIC_CHOICES == ("none", "prediction_error", "surprisal")
    assert ON_POLICY == ("trpo", "ppo") and OFF_POLICY == ("dqn", "ddpg")
    assert configs.ALGORITHMS == tuple(ALGORITHM_CLASSES)


def test_epoch_rows_are_built_by_field_name():
    values = {name: float(i) for i, name in enumerate(reversed(EPOCH_FIELDS))}
    row = epoch_row(**values)
    assert tuple(row) == EPOCH_FIELDS and row["epoch"] == len(EPOCH_FIELDS) - 1.0
    with pytest.raises(ValueError, match=r"missing fields \['wall_time'\]"):
        epoch_row(**{k: v for k, v in values.items() if k != "wall_time"})
    with pytest.raises(ValueError, match=r"unknown fields \['kl'\]"):
        epoch_row(**values, kl=0.1)
