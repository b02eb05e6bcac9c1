"""Learning with small budgets and fixed seeds (issue 3): TRPO and PPO on Pendulum-v0 and
CartpoleStabShort-v0 must clear thresholds set from measured runs with margin.

Each case trains with the thesis config on 4 in-process plants, seed 0, one torch
thread, and compares the mean epoch return of the last 5 epochs with the threshold.
CASES lists, per case, the untrained (first-epoch) return, the threshold, and the value
measured when the threshold was set (same seed: the same numbers on this CPU and wheel).
"""
import numpy as np
import pytest
import torch

from cartpole_sim import tasks
from rl_agent import config as configs
from rl_agent.algorithms import ALGORITHM_CLASSES


def train(algo, task_id, epochs, seed=0, envs=4, **overrides):
    """Mean episode return of every epoch."""
    torch.set_num_threads(1)
    config = configs.override(configs.load(configs.DEFAULT_CONFIGS[algo]), overrides)
    env = tasks.VecTaskEnv(task_id, envs, seed=seed)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=seed)
    return [float(agent.run_epoch(env).episode_returns.mean()) for _ in range(epochs)]


CASES = {
    # (algo, task, epochs): (first-epoch return, threshold, measured last-5 mean)
    ("trpo", "Pendulum-v0", 30): (-1211.4, -1000.0, -788.9),
    ("ppo", "Pendulum-v0", 40): (-1210.7, -1000.0, -851.1),
    ("trpo", "CartpoleStabShort-v0", 40): (337.8, 600.0, 809.7),
    ("ppo", "CartpoleStabShort-v0", 90): (338.3, 800.0, 1326.0),
}


@pytest.mark.parametrize("algo, task_id, epochs", list(CASES))
def test_learns_within_budget(algo, task_id, epochs):
    first, threshold, _ = CASES[(algo, task_id, epochs)]
    returns = train(algo, task_id, epochs)
    assert np.mean(returns[-5:]) > threshold > first


def test_same_seed_same_learning_curve():
    assert train("ppo", "CartpoleStabShort-v0", 3) == train("ppo", "CartpoleStabShort-v0", 3)
