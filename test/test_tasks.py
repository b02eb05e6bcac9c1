"""Tasks (thesis chapter 5, DESIGN §5): every reward, termination and truncation rule."""
import math

import numpy as np
import pytest

from cartpole_sim import physics, plant, tasks

UPRIGHT = math.pi


def test_dense_reward_by_hand():
    theta = np.array([0.0, math.pi / 2, math.pi, -math.pi, 2.0])
    np.testing.assert_allclose(tasks.dense_reward(theta, 0.0, 0.0),
                               [0.0, 1.0, 2.0, 2.0, 1.0 - math.cos(2.0)], atol=1e-15)


def test_no_info_reward_is_two_everywhere():
    np.testing.assert_array_equal(tasks.no_info_reward(np.array([0.0, 3.0]), 5.0, 1.0), [2.0, 2.0])


def test_sparse_reward_only_within_quarter_radian_of_upright():
    theta = np.array([UPRIGHT - 0.2, -UPRIGHT + 0.2, UPRIGHT - 0.26, 0.0, 2.0])
    expected = [1 - math.cos(UPRIGHT - 0.2), 1 - math.cos(-UPRIGHT + 0.2), 0.0, 0.0, 0.0]
    np.testing.assert_allclose(tasks.sparse_reward(theta, 0.0, 0.0), expected, atol=1e-15)


def test_nice_reward_eq_5_4_shifted_and_rescaled():
    penalty_max = 0.1 * 25.0 ** 2 + 0.001 * 5.0 ** 2          # 62.525
    scale = 2.0 / (2.0 + penalty_max)
    assert tasks.nice_reward(np.array(UPRIGHT), 0.0, 0.0) == pytest.approx(2.0)  # the maximum
    # hanging, θ̇ = 3, a = 4: R_sh = 0 − (0.9 + 0.016)
    assert tasks.nice_reward(np.array(0.0), 3.0, 4.0) == pytest.approx(
        (penalty_max - 0.916) * scale)
    worst = tasks.nice_reward(np.array(0.0), 25.0, 5.0)
    assert worst == pytest.approx(0.0, abs=1e-12) and worst >= 0.0


def test_end_rules():
    limit = physics.SAFE_X_LIMIT
    x = np.array([0.0, limit + 1e-9, -limit - 1e-9, limit, 0.0, 0.0, 0.0])
    theta = np.array([UPRIGHT, UPRIGHT, UPRIGHT, UPRIGHT, UPRIGHT - 0.26, UPRIGHT, 0.0])
    theta_dot = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 25.01, 0.0])
    np.testing.assert_array_equal(tasks.cartpole_end(x, theta, theta_dot, True),
                                  [False, True, True, False, True, True, True])
    np.testing.assert_array_equal(tasks.cartpole_end(x, theta, theta_dot, False),
                                  [False, True, True, False, False, True, False])


def test_unknown_task_lists_valid_ids():
    with pytest.raises(ValueError, match="CartpoleStabShort-v0, .*Pendulum-v0"):
        tasks.get_task("CartpoleStab-v9")


def test_returns_as_fraction_of_max():
    stab = tasks.get_task("CartpoleStabShort-v0")
    assert stab.max_return == 20000.0 and stab.fraction_of_max(9800.0) == pytest.approx(0.49)
    pendulum = tasks.get_task("Pendulum-v0")
    assert pendulum.fraction_of_max(0.0) == 1.0
    assert pendulum.fraction_of_max(pendulum.min_return) == 0.0
    assert stab.horizon_steps == 2000 and pendulum.horizon_steps == 200


def _manual_ticks(state, voltage, ticks, reward_fn, p):
    """Reference: rewards from pre-step states, summed over ``ticks`` held ticks."""
    total = 0.0
    for _ in range(ticks):
        total += float(reward_fn(np.array(state[1]), state[3], voltage))
        state = physics.cartpole_tick(*state, voltage, p)
    return total, state


@pytest.mark.parametrize("task_id", [t for t in tasks.TASKS if t != "Pendulum-v0"])
def test_action_repeat_sums_five_pre_step_rewards_and_clips(task_id):
    env = tasks.VecTaskEnv(task_id, num_envs=1, seed=11)
    env.reset()
    spec = env.spec
    state = tuple(env.plant.state[0])
    obs, reward, terminated, truncated, info = env.step([9.0])        # clipped to 5 V
    expected, expected_state = _manual_ticks(state, 5.0, 5, spec.reward, env.plant.params)
    assert reward[0] == pytest.approx(expected, abs=1e-12)
    assert tuple(env.plant.state[0]) == expected_state
    assert info["ticks"][0] == 5 and not terminated[0] and not truncated[0]
    np.testing.assert_array_equal(obs[0], physics.cartpole_observation(*expected_state))
    shadow, _ = _manual_ticks(state, 5.0, 5, tasks.dense_reward, env.plant.params)
    assert info["shadow_reward"][0] == pytest.approx(shadow, abs=1e-12)


def test_termination_within_a_repeat_stops_the_ticks():
    env = tasks.VecTaskEnv("CartpoleSwingShort-v0", num_envs=2, seed=0)
    env.reset()
    # env 0 sits just inside the track moving out at 0.5 m/s: it crosses after 2 ticks
    env.plant.set_state([[physics.SAFE_X_LIMIT - 0.0015, 0.0, 0.5, 0.0], [0.0, 0.0, 0.0, 0.0]])
    state0 = tuple(env.plant.state[0])
    _, reward, terminated, truncated, info = env.step([5.0, 0.0])
    assert list(terminated) == [True, False] and not truncated.any()
    ticks = int(info["ticks"][0])
    assert 1 <= ticks < 5
    expected, expected_state = _manual_ticks(state0, 5.0, ticks, tasks.dense_reward,
                                             env.plant.params)
    assert reward[0] == pytest.approx(expected, abs=1e-12)
    assert tuple(env.state[0]) == expected_state   # the episode ends at the terminal tick
    assert abs(expected_state[0]) > physics.SAFE_X_LIMIT
    assert info["ticks"][1] == 5


def test_stabilisation_ends_when_the_pole_falls_and_swing_up_does_not():
    for task_id, ends in (("CartpoleStabShort-v0", True), ("CartpoleSwingShort-v0", False)):
        env = tasks.VecTaskEnv(task_id, num_envs=1, seed=0)
        env.reset()
        env.plant.set_state([[0.0, UPRIGHT - 0.249, 0.0, -2.0]])
        _, _, terminated, _, _ = env.step([0.0])
        assert terminated[0] == ends


def test_pole_speed_cut_off_terminates():
    env = tasks.VecTaskEnv("CartpoleSwingShort-v0", num_envs=1, seed=0)
    env.reset()
    env.plant.set_state([[0.0, 0.0, 0.0, tasks.POLE_SPEED_LIMIT + 0.5]])
    _, _, terminated, _, info = env.step([0.0])
    assert terminated[0] and info["ticks"][0] == 1


def test_truncation_at_the_horizon_counts_only_the_remaining_ticks():
    env = tasks.VecTaskEnv("CartpoleStabShortNoInfo-v0", num_envs=1, seed=0)
    env.reset()
    env.plant.set_state([[0.0, UPRIGHT, 0.0, 0.0]])
    env.elapsed[:] = tasks.HORIZON_TICKS - 3
    _, reward, terminated, truncated, info = env.step([0.0])
    assert truncated[0] and not terminated[0]
    assert info["ticks"][0] == 3 and reward[0] == 6.0


def test_sparse_task_reports_the_dense_shadow_reward():
    env = tasks.VecTaskEnv("CartpoleSwingShortSparse-v0", num_envs=1, seed=0)
    env.reset()
    _, reward, _, _, info = env.step([1.0])
    assert reward[0] == 0.0 and info["shadow_reward"][0] > 0.0


def test_reset_starts_and_per_env_seeds():
    stab = tasks.VecTaskEnv("CartpoleStabShort-v0", num_envs=8, seed=100)
    obs = stab.reset()
    angles = np.arctan2(obs[:, 1], obs[:, 2])
    assert np.all(tasks.distance_from_upright(angles) < 0.11)   # ±0.1 plus the hidden tick
    swing = tasks.VecTaskEnv("CartpoleSwingShort-v0", num_envs=8, seed=100)
    angles = np.arctan2(*swing.reset()[:, 1:3].T)
    assert np.all(np.abs(angles) < 0.01 * math.pi + 0.01)
    # env i of seed s sees what a single env (a sim node) seeded s + i sees
    single = tasks.VecTaskEnv("CartpoleStabShort-v0", num_envs=1, seed=103)
    np.testing.assert_array_equal(single.reset()[0], obs[3])
    # partial reset touches only the masked envs
    before = stab.state.copy()
    stab.reset(mask=np.arange(8) == 2)
    changed = np.any(stab.state != before, axis=1)
    assert list(np.flatnonzero(changed)) == [2]


def test_pendulum_task_matches_gym_equations():
    env = tasks.VecTaskEnv("Pendulum-v0", num_envs=2, seed=4)
    obs = env.reset()
    theta, theta_dot = env.theta.copy(), env.theta_dot.copy()
    np.testing.assert_allclose(obs, np.stack([np.cos(theta), np.sin(theta), theta_dot], 1))
    _, reward, terminated, truncated, _ = env.step([3.0, -1.0])         # 3 clipped to 2
    np.testing.assert_allclose(reward, -physics.pendulum_cost(theta, theta_dot,
                                                              np.array([2.0, -1.0])))
    assert not terminated.any() and not truncated.any()
    for _ in range(199):
        _, _, terminated, truncated, _ = env.step([0.0, 0.0])
    assert truncated.all() and not terminated.any()


def test_scalar_and_batch_plant_paths_agree_bit_for_bit():
    """Up to SCALAR_PATH_MAX_ENVS plants step on Python floats, more on arrays: env i of
    a large env equals env i of a small one with the same seed."""
    small = tasks.VecTaskEnv("CartpoleSwingShort-v0", num_envs=2, seed=5)
    large = tasks.VecTaskEnv("CartpoleSwingShort-v0", num_envs=plant.SCALAR_PATH_MAX_ENVS + 3,
                             seed=5)
    np.testing.assert_array_equal(small.reset(), large.reset()[:2])
    rng = np.random.default_rng(0)
    for _ in range(300):
        action = rng.uniform(-5, 5, large.num_envs)
        a = small.step(action[:2])
        b = large.step(action)
        np.testing.assert_array_equal(a[0], b[0][:2])
        np.testing.assert_array_equal(a[1], b[1][:2])
