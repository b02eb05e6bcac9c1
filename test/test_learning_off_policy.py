"""Learning with small budgets and fixed seeds (issue 4): DQN on CartpoleStabShort-v0 and
DDPG on Pendulum-v0 must clear thresholds set from measured runs with margin.

Each case trains on 4 in-process plants, seed 0, one torch thread, and compares the mean
epoch return of the last 5 epochs with the threshold. The thesis configs are tuned for
1500 swing-up epochs (DQN: Hardtanh, an update every 10 steps, a target copy every 5000;
DDPG: τ = 0.001): at a budget of seconds they barely move, so each case overrides a few
keys (OVERRIDES). CASES lists the untrained (first-epoch) return, the threshold, and the
values measured when the threshold was set (seeds 0, 1, 2; the test runs seed 0), with
the CPU time of seed 0 on this 2-core machine.
"""
import numpy as np
import pytest
import torch

from cartpole_sim import tasks
from rl_agent import config as configs
from rl_agent.algorithms import ALGORITHM_CLASSES

OVERRIDES = {
    "dqn": {"activation": "ReLU", "steps_between_updates": 2,
            "steps_between_frozen_network_updates": 1000, "batch_size": 64},
    # ±2 N m is the pendulum's torque range; ReLU is the thesis's DDPG choice (§6.3)
    "ddpg": {"action_space": [-2.0, 2.0], "activation": "ReLU", "steps_between_updates": 2,
             "batch_size": 128, "target_network_update_factor": 0.01, "l_rate_actor": 1e-3},
}


def train(algo, task_id, epochs, seed=0, envs=4):
    """Mean episode return of every epoch."""
    torch.set_num_threads(1)
    config = configs.override(configs.load(configs.DEFAULT_CONFIGS[algo]), OVERRIDES[algo])
    env = tasks.VecTaskEnv(task_id, envs, seed=seed)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=seed)
    return [float(agent.run_epoch(env).episode_returns.mean()) for _ in range(epochs)]


CASES = {
    # (algo, task, epochs): (first-epoch return, threshold, measured last-5 means, seeds 0/1/2)
    # dqn: ~25k samples, 24 s CPU (seed 0); the max return is 20000 (2000 steps of ~10)
    ("dqn", "CartpoleStabShort-v0", 80): (308.4, 800.0, (1758.0, 1873.8, 1908.6)),
    # ddpg: 9600 samples, 9 s CPU (seed 0); 0 is the best possible return
    ("ddpg", "Pendulum-v0", 12): (-1516.3, -700.0, (-289.8, -236.1, -308.2)),
}


@pytest.mark.parametrize("algo, task_id, epochs", list(CASES))
def test_learns_within_budget(algo, task_id, epochs):
    first, threshold, _ = CASES[(algo, task_id, epochs)]
    returns = train(algo, task_id, epochs)
    assert np.mean(returns[-5:]) > threshold > first


def test_same_seed_same_learning_curve():
    assert train("dqn", "CartpoleStabShort-v0", 6) == train("dqn", "CartpoleStabShort-v0", 6)
    assert train("ddpg", "Pendulum-v0", 2) == train("ddpg", "Pendulum-v0", 2)
