"""Physics (DESIGN §4): the equations, equilibria, energy, linearisation, batching, seeding."""
import dataclasses
import math

import numpy as np
import pytest

from cartpole_sim import physics, tasks


@pytest.fixture(params=physics.MODELS)
def params(request):
    return physics.cartpole_params(request.param)


def test_derived_constants_by_hand():
    p = physics.cartpole_params()
    assert p.J_eq == pytest.approx(0.37 + 3.71 ** 2 * 3.9e-7 / 6.35e-3 ** 2)
    assert p.J_eq == pytest.approx(0.503126, abs=1e-6)
    assert p.J_p == pytest.approx(0.127 * 0.16825 ** 2 / 3)
    # F = 3.71·0.00767/(2.6·6.35e-3) · (V − 3.71·0.00767·ẋ/6.35e-3)
    assert physics.motor_force(0.0, 1.0, p) == pytest.approx(1.723543, abs=1e-6)
    assert physics.motor_force(0.1, 0.0, p) == pytest.approx(-1.723543 * 0.4481213, rel=1e-6)
    long = physics.cartpole_params(pole="long")
    assert (long.m_p, long.l_p) == (0.23, 0.3205)


def test_invalid_model_and_pole_list_valid_values():
    with pytest.raises(ValueError, match="quanser_v19, physical"):
        physics.cartpole_params("v20")
    with pytest.raises(ValueError, match="short, long"):
        physics.cartpole_params(pole="medium")


def test_hanging_rest_is_an_exact_equilibrium(params):
    assert physics.cartpole_accelerations(0.0, 0.0, 0.0, 0.0, params) == (0.0, 0.0)
    state = (0.0, 0.0, 0.0, 0.0)
    for _ in range(1000):
        state = physics.cartpole_tick(*state, 0.0, params)
    assert state == (0.0, 0.0, 0.0, 0.0)


def test_upright_rest_is_an_equilibrium(params):
    x_ddot, theta_ddot = physics.cartpole_accelerations(math.pi, 0.0, 0.0, 0.0, params)
    assert abs(x_ddot) < 1e-14 and abs(theta_ddot) < 1e-13   # sin(π) = 1.2e-16, not 0


def test_upright_linearisation_matches_hand_derivation_and_is_unstable():
    """At θ = π (φ = θ − π): M [ẍ, φ̈] = [F(V, ẋ) − B_eq ẋ, −B_p φ̇ + m_p l_p g φ]."""
    for pole in physics.POLES:
        p = physics.cartpole_params(pole=pole)
        A, B = physics.upright_linearisation(p)
        mpl = p.m_p * p.l_p
        M = np.array([[p.J_eq + p.m_p, -mpl], [-mpl, p.J_p + p.m_p * p.l_p ** 2]])
        Minv = np.linalg.inv(M)
        # columns of the generalised-force Jacobian w.r.t. (x, φ, ẋ, φ̇) and V
        dQ = np.array([[0.0, 0.0, -(p.B_eq + p.force_gain * p.back_emf_gain), 0.0],
                       [0.0, mpl * p.g, 0.0, -p.B_p]])
        expected_A = np.vstack([[0, 0, 1, 0], [0, 0, 0, 1], Minv @ dQ])
        expected_B = np.vstack([[[0.0]], [[0.0]], Minv @ np.array([[p.force_gain], [0.0]])])
        np.testing.assert_allclose(A, expected_A, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(B, expected_B, rtol=1e-6, atol=1e-9)
        eigenvalues = np.linalg.eigvals(A)
        unstable = eigenvalues[eigenvalues.real > 1e-9]
        assert len(unstable) == 1 and abs(unstable[0].imag) < 1e-12
        # Frictionless bound: λ² = m_p l_p g (J_eq + m_p) / det M; damping lowers it a bit.
        frictionless = math.sqrt(mpl * p.g * M[0, 0] / np.linalg.det(M))
        assert 0.8 * frictionless < unstable[0].real < frictionless
    short_unstable = max(np.linalg.eigvals(physics.upright_linearisation(
        physics.cartpole_params())[0]).real)
    assert short_unstable == pytest.approx(6.480, abs=1e-3)   # 1/s, measured


def _energy_trace(p, seconds, theta0=1.0, dt=physics.DT):
    state = (0.0, theta0, 0.0, 0.0)
    energies = []
    for _ in range(int(round(seconds / dt))):
        state = physics.cartpole_tick(*state, 0.0, p, dt=dt)
        energies.append(physics.cartpole_energy(state[1], state[2], state[3], p))
    return np.array(energies)


def _undamped(model):
    """Damping and input off: B_eq = B_p = 0 and no back-EMF (K_m = 0); V = 0 in the trace."""
    return dataclasses.replace(physics.cartpole_params(model), B_eq=0.0, B_p=0.0, K_m=0.0)


def _max_relative_energy_error(p, dt):
    energy = _energy_trace(p, seconds=4.0, dt=dt)
    e0 = physics.cartpole_energy(1.0, 0.0, 0.0, p)
    return np.max(np.abs(energy - e0)) / e0


def test_physical_model_conserves_energy_without_damping_and_input():
    """The physical equations conserve energy: the only error is the integrator's, first
    order in dt (measured: 3.3 % over 10 s at 500 Hz, halving with every halving of dt)."""
    p = _undamped("physical")
    errors = [_max_relative_energy_error(p, dt) for dt in (1 / 500, 1 / 1000, 1 / 2000)]
    assert errors[0] < 0.035
    assert 1.8 < errors[0] / errors[1] < 2.2 and 1.8 < errors[1] / errors[2] < 2.2


def test_v19_centripetal_sign_breaks_energy_conservation():
    """V19's minus sign is not physics: its energy error does not vanish as dt → 0
    (measured: 6.3 % at every dt from 1/500 to 1/4000 s)."""
    p = _undamped("quanser_v19")
    errors = [_max_relative_energy_error(p, dt) for dt in (1 / 500, 1 / 2000)]
    assert min(errors) > 0.05 and errors[1] > 0.9 * errors[0]


def test_damping_only_removes_energy():
    energy = _energy_trace(physics.cartpole_params("physical"), seconds=5.0, theta0=2.5)
    per_tenth = energy[::50]
    assert np.all(np.diff(per_tenth) < 0)
    assert per_tenth[-1] < 0.5 * per_tenth[0]


def test_batch_of_64_equals_64_single_runs_bit_for_bit(params):
    rng = np.random.default_rng(7)
    n, ticks = 64, 1500
    start = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-math.pi, math.pi, n),
                             rng.uniform(-1, 1, n), rng.uniform(-10, 10, n)])
    voltages = rng.uniform(-6, 6, (ticks, n))
    batch = physics.CartpoleBatch(n, params)
    batch.set_state(start)
    for t in range(ticks):
        batch.tick(voltages[t])
    for i in range(n):
        single = physics.Cartpole(params, start[i])
        for t in range(ticks):
            single.tick(voltages[t, i])
        assert single.state == tuple(batch.state[i]), f"env {i} differs"


def test_same_seed_same_trajectory_other_seed_differs():
    def rollout(seed):
        env = tasks.VecTaskEnv("CartpoleSwingShort-v0", num_envs=3, seed=seed)
        observations = [env.reset()]
        for k in range(200):
            observations.append(env.step(np.full(3, 4.0 * math.sin(k / 10)))[0])
        return np.array(observations)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_wrap_angle_range():
    angles = np.linspace(-20, 20, 10001)
    wrapped = physics.wrap_angle(angles)
    assert wrapped.min() >= -math.pi and wrapped.max() < math.pi
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    assert physics.wrap_angle(math.pi) == -math.pi
    just_below = np.nextafter(-math.pi, -4.0)       # (θ + π) % 2π rounds up to 2π here
    for wrapped in (physics.wrap_angle(float(just_below)), physics.wrap_angle(just_below)):
        assert -math.pi <= wrapped < math.pi


def test_reset_distribution_and_hidden_step():
    rng = np.random.default_rng(0)
    p = physics.cartpole_params()
    for _ in range(200):
        x, theta, _, _ = physics.sample_initial_state(rng, "upright")
        assert x == 0.0 and tasks.distance_from_upright(theta) <= 0.1
        assert abs(physics.sample_initial_state(rng, "hanging")[1]) <= 0.01 * math.pi
    first = physics.reset_state(np.random.default_rng(5), "upright", p)
    drawn = physics.sample_initial_state(np.random.default_rng(5), "upright")
    assert first == physics.cartpole_tick(*drawn, 0.0, p)
    assert first != drawn
    with pytest.raises(ValueError, match="upright, hanging"):
        physics.sample_initial_state(rng, "sideways")


def test_pendulum_step_by_hand():
    theta, theta_dot = physics.pendulum_tick(0.5, 0.1, 1.0)
    expected_dot = 0.1 + (15.0 * math.sin(0.5) + 3.0) * 0.05
    assert theta_dot == pytest.approx(expected_dot, abs=1e-12)
    assert theta == pytest.approx(0.5 + expected_dot * 0.05, abs=1e-12)
    assert physics.pendulum_tick(0.0, 7.99, 2.0)[1] == 8.0      # speed clipped to ±8
    assert physics.pendulum_cost(2 * math.pi + 0.5, 1.0, 2.0) == pytest.approx(
        0.25 + 0.1 + 0.004)
