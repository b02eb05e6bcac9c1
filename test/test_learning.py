"""Learning with small budgets and fixed seeds (issues 3–4): TRPO and PPO on Pendulum-v0
and CartpoleStabShort-v0, DQN on CartpoleStabShort-v0 and DDPG on Pendulum-v0 must clear
thresholds set from measured runs with margin.

Each case trains on 4 in-process plants, seed 0, one torch thread, and compares the mean
epoch return of the last 5 epochs with the threshold. TRPO/PPO use the thesis configs
as they are. The off-policy configs are tuned for 1500 swing-up epochs (DQN: Hardtanh, an
update every 10 steps, a target copy every 5000; DDPG: τ = 0.001): at a budget of seconds
they barely move, so those cases override a few keys (OVERRIDES). CASES lists, per case,
the untrained (first-epoch) return, the threshold, and the values measured when the
threshold was set (same seed: the same numbers on this CPU and wheel).
"""
import numpy as np
import pytest
import torch

from cartpole_sim import tasks
from rl_agent import config as configs
from rl_agent.algorithms.registry import ALGORITHM_CLASSES

OVERRIDES = {
    "dqn": {"activation": "ReLU", "steps_between_updates": 2,
            "steps_between_frozen_network_updates": 1000, "batch_size": 64},
    # ±2 N m is the pendulum's torque range; ReLU is the thesis's DDPG choice (§6.3)
    "ddpg": {"action_space": [-2.0, 2.0], "activation": "ReLU", "steps_between_updates": 2,
             "batch_size": 128, "target_network_update_factor": 0.01, "l_rate_actor": 1e-3},
}

CASES = {
    # (algo, task, epochs): (first-epoch return, threshold, measured last-5 mean(s))
    ("trpo", "Pendulum-v0", 30): (-1211.4, -1000.0, -788.9),
    ("ppo", "Pendulum-v0", 40): (-1210.7, -1000.0, -851.1),
    ("trpo", "CartpoleStabShort-v0", 40): (337.8, 600.0, 809.7),
    ("ppo", "CartpoleStabShort-v0", 90): (338.3, 800.0, 1326.0),
    # dqn: ~25k samples, 24 s CPU; measured for seeds 0/1/2 (the test runs seed 0)
    ("dqn", "CartpoleStabShort-v0", 80): (308.4, 800.0, (1758.0, 1873.8, 1908.6)),
    # ddpg: 9600 samples, 9 s CPU; 0 is the best possible return
    ("ddpg", "Pendulum-v0", 12): (-1516.3, -700.0, (-289.8, -236.1, -308.2)),
}


def train(algo, task_id, epochs, seed=0, envs=4):
    """Mean episode return of every epoch."""
    torch.set_num_threads(1)
    config = configs.override(configs.load(configs.DEFAULT_CONFIGS[algo]),
                              OVERRIDES.get(algo, {}))
    env = tasks.VecTaskEnv(task_id, envs, seed=seed)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=seed)
    return [float(agent.run_epoch(env).episode_returns.mean()) for _ in range(epochs)]


@pytest.mark.parametrize("algo, task_id, epochs", list(CASES))
def test_learns_within_budget(algo, task_id, epochs):
    first, threshold, _ = CASES[(algo, task_id, epochs)]
    returns = train(algo, task_id, epochs)
    assert np.mean(returns[-5:]) > threshold > first


@pytest.mark.parametrize("algo, task_id, epochs", [
    ("ppo", "CartpoleStabShort-v0", 3), ("dqn", "CartpoleStabShort-v0", 6),
    ("ddpg", "Pendulum-v0", 2)])
def test_same_seed_same_learning_curve(algo, task_id, epochs):
    assert train(algo, task_id, epochs) == train(algo, task_id, epochs)
