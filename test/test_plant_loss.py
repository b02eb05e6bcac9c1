"""A plant that stops answering costs its episode, not the run (docs/reliability.md):
the rollouts of both families drop the unfinished episode, start it again once the plant
is back, and never see the lost plant's meaningless rows. ROS-free: a stand-in plant."""
import numpy as np
import torch

from cartpole_sim import tasks
from cartpole_sim.plant import LocalCartpolePlant, VecPlant
from rl_agent import config as configs
from rl_agent.algorithms.dqn import DQN
from rl_agent.algorithms.rollout import collect_episodes

torch.set_num_threads(1)
TASK = "CartpoleStabShort-v0"


class LosingPlant(LocalCartpolePlant):
    """In-process plants of which ``victim`` stops answering at advance number ``at``:
    its rows are then NaN (meaningless) and it is lost until its next reset."""

    def __init__(self, num_envs, victim, at):
        super().__init__(num_envs)
        self.victim, self.at = victim, at
        self.advances = self.recoveries = 0
        self.lost = np.zeros(num_envs, dtype=bool)

    def advance(self, voltage, ticks, active=None):
        trajectory = super().advance(voltage, ticks, active)
        self.advances += 1
        if self.advances == self.at:
            self.lost[self.victim] = True
        trajectory[:, self.lost] = np.nan
        return trajectory

    def lost_plants(self):
        return self.lost.copy()

    def reset(self, indices, start):
        for i in indices:
            if self.lost[i]:
                self.recoveries += 1
                self.lost[i] = False
        return super().reset(indices, start)


def _env(plant):
    return tasks.VecTaskEnv(TASK, plant.num_envs, plant=plant)


def _zero_volts(obs):
    return np.zeros((len(obs), 1)), np.zeros(len(obs))


def test_the_stand_in_is_a_vec_plant():
    assert isinstance(LosingPlant(2, 1, 3), VecPlant)


def test_an_on_policy_rollout_drops_the_lost_episode_and_runs_another():
    plain = collect_episodes(_env(LocalCartpolePlant(2)), _zero_volts, 3)
    plant = LosingPlant(2, victim=1, at=5)
    rollout = collect_episodes(_env(plant), _zero_volts, 3)
    assert plant.recoveries == 1
    assert len(rollout.episode_lengths) == 3               # as many episodes as asked
    assert rollout.samples == rollout.episode_lengths.sum()  # no step of the lost one
    assert np.isfinite(rollout.obs).all() and np.isfinite(rollout.next_obs).all()
    # plant 0 never noticed: its episodes are the undisturbed run's
    first_obs_of_plant_0 = _env(LocalCartpolePlant(2)).reset()[0]
    assert _episode(plain, first_obs_of_plant_0) == _episode(rollout, first_obs_of_plant_0)


def _episode(rollout, first_obs):
    """The observations of the episode of ``rollout`` that starts at ``first_obs``."""
    starts = np.concatenate([[0], np.cumsum(rollout.episode_lengths)[:-1]])
    for start, length in zip(starts, rollout.episode_lengths):
        if np.array_equal(rollout.obs[start], first_obs):
            return rollout.obs[start:start + length].tolist()
    raise AssertionError("no episode starts there")


def test_an_off_policy_epoch_stores_no_lost_step_and_counts_no_lost_episode():
    config = configs.override(configs.load(configs.DEFAULT_CONFIGS["dqn"]),
                              {"batch_size": 16, "replay_storage_size": 5000})
    agent = DQN(config, 5, 1, seed=0)
    plant = LosingPlant(2, victim=0, at=7)
    result = agent.run_epoch(_env(plant))
    assert plant.recoveries == 1
    assert len(result.episode_returns) == 2                  # one whole episode per plant
    # the 6 steps before the loss are true transitions and stay; the 7th never came
    assert len(agent.buffer) == result.episode_lengths.sum() + 6 == result.samples + 6
    assert np.isfinite(agent.buffer.obs[:len(agent.buffer)]).all()
    assert np.isfinite(agent.buffer.next_obs[:len(agent.buffer)]).all()
