"""The gymnasium adapter: API conformance, registration, seeding, and equality with the
task env it wraps."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cartpole_sim import gym_env, tasks

TASK_IDS = list(tasks.TASKS)
# The one check_env warning we accept: the thesis's actions are volts, not [-1, 1].
ACTION_RANGE_ADVICE = r".*For Box action spaces, we recommend using a symmetric and normalized"
# pytest shows every DeprecationWarning, overriding the filter the module installs for
# gymnasium's misleading "Pendulum-v0 is out of date" notice; restate it for pytest.
pytestmark = pytest.mark.filterwarnings(
    "ignore:.*The environment Pendulum-v0 is out of date:DeprecationWarning")


def random_actions(env, count, seed=0):
    """``count`` actions drawn uniformly from a little beyond the action range (so the
    clipping is exercised)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.2, 1.2, size=(count, 1)) * env.unwrapped.max_action


def rollout(env, seed, actions, options=None):
    """(obs, reward, terminated, truncated, shadow) per step until the episode ends."""
    steps = [(env.reset(seed=seed, options=options)[0], 0.0, False, False, 0.0)]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        steps.append((obs, reward, terminated, truncated, info["shadow_reward"]))
        if terminated or truncated:
            break
    return steps


def vec_rollout(task_id, seed, actions, model="quanser_v19"):
    """:func:`rollout` of a one-env :class:`tasks.VecTaskEnv`."""
    vec = tasks.VecTaskEnv(task_id, 1, seed, model=model)
    steps = [(vec.reset()[0], 0.0, False, False, 0.0)]
    for action in actions:
        obs, reward, terminated, truncated, info = vec.step(action)
        steps.append((obs[0], reward[0], terminated[0], truncated[0], info["shadow_reward"][0]))
        if terminated[0] or truncated[0]:
            break
    return steps


def assert_same_steps(got, expected):
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_check_env_passes(task_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_env.silence_pendulum_version_notice()
        warnings.filterwarnings("ignore", message=ACTION_RANGE_ADVICE)
        check_env(gym.make(task_id).unwrapped)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_make_steps_without_warnings(task_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_env.silence_pendulum_version_notice()  # what importing the module installed
        env = gym.make(task_id)
        env.reset(seed=0)
        env.step(env.action_space.sample())
    assert env.spec.max_episode_steps is None  # no TimeLimit: the task env truncates


def test_gymnasium_pendulum_v1_is_left_alone():
    assert gym.spec("Pendulum-v1").entry_point != gym_env.ENTRY_POINT
    assert gym.spec("Pendulum-v0").entry_point == gym_env.ENTRY_POINT


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_same_seed_same_trajectory(task_id):
    env = gym.make(task_id)
    actions = random_actions(env, 200)
    first = rollout(env, 7, actions)
    assert_same_steps(rollout(env, 7, actions), first)
    assert not np.array_equal(env.reset(seed=8)[0], first[0][0])


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_matches_vec_task_env(task_id):
    env = gym.make(task_id)
    actions = random_actions(env, 300, seed=1)
    assert_same_steps(rollout(env, 3, actions), vec_rollout(task_id, 3, actions))


def test_model_option_switches_dynamics():
    task_id = "CartpoleSwingShort-v0"
    env = gym.make(task_id)
    actions = np.full((100, 1), 5.0)
    v19 = rollout(env, 2, actions)
    physical = rollout(env, 2, actions, options={"model": "physical"})
    assert env.unwrapped.model == "physical"
    assert_same_steps(physical, vec_rollout(task_id, 2, actions, model="physical"))
    assert not np.array_equal(v19[-1][0], physical[-1][0])


def test_time_limit_truncates_once_then_step_raises():
    env = gym.make("CartpoleSwingShort-v0")  # a hanging pole at 0 V never ends early
    env.reset(seed=0)
    zero = np.zeros(1, dtype=np.float32)
    ends = [env.step(zero)[2:4] for _ in range(env.unwrapped.horizon_steps)]
    assert ends[-1] == (False, True)
    assert not any(any(end) for end in ends[:-1])
    with pytest.raises(gym_env.EpisodeEndedError, match="call reset"):
        env.step(zero)


def test_invalid_use_is_refused():
    with pytest.raises(ValueError, match="render_mode"):
        gym_env.TaskEnv("CartpoleStabShort-v0", render_mode="human")
    env = gym_env.TaskEnv("CartpoleStabShort-v0")
    with pytest.raises(gym.error.ResetNeeded, match="before step"):
        env.step(np.zeros(1))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"pole": "long"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan]))
