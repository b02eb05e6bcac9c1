"""The classical baseline (cartpole_sim.controller): LQR design, mode switching and the
returns it reaches in the thesis's tasks. About 5 s on one core.

Measured with benchmarks/controller_returns.py --seeds 10 (seeds 0–9); returns are raw over
10000 ticks, max 20000:

| model       | task                  | return min–max   | fraction min | first upright tick |
|-------------|-----------------------|------------------|--------------|--------------------|
| quanser_v19 | CartpoleSwingShort-v0 | 18422 – 18586    | 0.921        | 985 – 1060         |
| physical    | CartpoleSwingShort-v0 | 18085 – 18249    | 0.904        | 1345 – 1410        |
| both        | CartpoleStabShort-v0  | 19999.9 – 20000  | 1.000        | 0                  |
"""
import math

import numpy as np
import pytest

from cartpole_sim import controller, physics, tasks

# Thresholds: about 2 % of max (400) below the worst measured return, and ~25 % more
# swing-up time than the slowest measured run.
SWING_MIN_FRACTION = {"quanser_v19": 0.90, "physical": 0.885}
SWING_MAX_UPRIGHT_TICK = {"quanser_v19": 1300, "physical": 1750}
STAB_MIN_FRACTION = 0.9995   # measured ≥ 0.999995: within 0.01 rad of upright by step 8


@pytest.fixture(params=physics.MODELS)
def model(request):
    return request.param


def test_hold_discretisation_matches_simulator_near_upright(model):
    """Φ s + Γ V equals five simulator ticks from a small offset about upright (the map is
    the simulator's own semi-implicit Euler, so only the O(δ²) nonlinearity remains)."""
    params = physics.cartpole_params(model)
    Phi, Gamma = controller.hold_discretisation(*physics.upright_linearisation(params))
    offset, volts = np.array([1e-4, -2e-4, 3e-4, 5e-4]), 1e-3
    state = (offset[0], math.pi + offset[1], offset[2], offset[3])
    for _ in range(controller.CONTROL_TICKS):
        state = physics.cartpole_tick(*state, volts, params)
    simulated = np.array([state[0], physics.wrap_angle(state[1] - math.pi), state[2], state[3]])
    predicted = Phi @ offset + Gamma[:, 0] * volts
    assert np.allclose(predicted, simulated, rtol=1e-5, atol=1e-10)
    # one tick of forward Euler per period would be off by far more than that
    A, B = physics.upright_linearisation(params)
    euler = offset + controller.CONTROL_PERIOD * (A @ offset + B[:, 0] * volts)
    assert np.max(np.abs(euler - simulated)) > 100 * np.max(np.abs(predicted - simulated))


def test_lqr_gain_solves_riccati_and_stabilises_the_held_plant(model):
    """Open loop the upright is unstable (|λ| = e^{6.48·0.01} ≈ 1.067 for the short pole);
    closed loop every discrete eigenvalue lies inside the unit circle (measured max 0.983)."""
    c = controller.SwingUpBalanceController(physics.cartpole_params(model))
    Q, R = np.diag(controller.STATE_WEIGHTS), np.array([[controller.VOLTAGE_WEIGHT]])
    P = controller.solve_discrete_riccati(c.Phi, c.Gamma, Q, R)
    residual = Q + c.Phi.T @ P @ c.Phi - c.Phi.T @ P @ c.Gamma @ np.linalg.solve(
        R + c.Gamma.T @ P @ c.Gamma, c.Gamma.T @ P @ c.Phi) - P
    assert np.max(np.abs(residual)) < 1e-6 * np.max(np.abs(P))
    assert np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)
    assert max(abs(np.linalg.eigvals(c.Phi))) > 1.05
    closed_loop = c.Phi - np.outer(c.Gamma[:, 0], c.gain)
    assert max(abs(np.linalg.eigvals(closed_loop))) < 0.99
    # signs: θ just beyond π puts the pole's centre at x + l_p sin θ < x, so the cart is
    # driven towards −x (negative volts) to get back under it, and vice versa
    assert c.balance_voltage((0.0, math.pi + 0.01, 0.0, 0.0)) < 0.0 < c.balance_voltage(
        (0.0, math.pi - 0.01, 0.0, 0.0))


def test_voltage_stays_within_limit_on_random_states():
    c = controller.SwingUpBalanceController()
    rng = np.random.default_rng(0)
    low, high = [-0.3, -math.pi, -1.0, -20.0], [0.3, math.pi, 1.0, 20.0]
    volts = [c.voltage(state) for state in rng.uniform(low, high, size=(500, 4))]
    assert max(abs(v) for v in volts) <= tasks.MAX_VOLTAGE
    assert max(abs(v) for v in volts) == tasks.MAX_VOLTAGE  # saturation is reached


def test_mode_switch_has_hysteresis():
    """LQR within catch_angle (0.5 rad) of upright, swing-up again only beyond 0.9 rad."""
    c = controller.SwingUpBalanceController()
    for distance, balancing in [(1.2, False), (0.7, False), (0.4, True), (0.7, True),
                                (0.95, False), (0.0, True)]:
        c.voltage((0.0, math.pi - distance, 0.0, 0.0))
        assert c.balancing is balancing, distance
    c.reset()
    assert not c.balancing


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_swings_up_and_balances_for_the_whole_horizon(model, seed):
    result = controller.run_episode("CartpoleSwingShort-v0", seed, model)
    assert result["truncated"] and not result["terminated"]
    assert result["ticks"] == tasks.HORIZON_TICKS and result["steps"] == 2000
    assert result["upright_tick"] <= SWING_MAX_UPRIGHT_TICK[model]
    assert result["fraction"] >= SWING_MIN_FRACTION[model]
    assert result["return"] == pytest.approx(result["fraction"] * 20000.0)
    assert result["shadow_return"] == pytest.approx(result["return"])  # dense task


@pytest.mark.parametrize("seed", range(5))
def test_stabilisation_holds_for_the_whole_horizon(model, seed):
    result = controller.run_episode("CartpoleStabShort-v0", seed, model)
    assert result["truncated"] and not result["terminated"]
    assert result["ticks"] == tasks.HORIZON_TICKS and result["upright_tick"] == 0
    assert result["fraction"] >= STAB_MIN_FRACTION


def test_run_episode_rejects_the_pendulum():
    with pytest.raises(ValueError, match="not a cart-pole task"):
        controller.run_episode("Pendulum-v0", 0)


def test_unfiltered_velocity_inverts_the_first_order_filter():
    # a ramp v = a t through ω/(s + ω) settles to v_f = a (t − 1/ω): v_f + v̇_f/ω = a t
    a, corner, period = 3.0, physics.VELOCITY_FILTER, controller.CONTROL_PERIOD
    for t in (0.5, 1.0, 2.0):
        filtered, before = a * (t - 1 / corner), a * (t - period - 1 / corner)
        assert controller.unfiltered_velocity(filtered, before, corner) == pytest.approx(a * t)
    assert controller.unfiltered_velocity(1.25, None, corner) == 1.25


def test_swings_up_and_balances_on_filtered_velocities_only_when_it_undoes_the_filter():
    """The real robot's velocities pass 50/(s+50) (per tick, of the unwrapped positions);
    the controller catches the pole only with ``velocity_filter``."""
    decay = math.exp(-physics.VELOCITY_FILTER * physics.DT)
    results = {}
    for velocity_filter in (None, physics.VELOCITY_FILTER):
        cart = physics.Cartpole(state=(0.0, 0.05, 0.0, 0.0))
        ctrl = controller.SwingUpBalanceController(velocity_filter=velocity_filter)
        positions, velocities, upright = (0.0, 0.05), [0.0, 0.0], 0
        for _ in range(1500):
            x, theta, _, _ = cart.state
            volts = ctrl.voltage((x, theta, *velocities))
            for _ in range(controller.CONTROL_TICKS):
                state = cart.tick(volts)
                velocities = [decay * v + (1 - decay) * physics.wrap_angle(q - p) / physics.DT
                              for v, q, p in zip(velocities, state[:2], positions)]
                positions = state[:2]
            upright += tasks.distance_from_upright(cart.state[1]) < 0.25
        results[velocity_filter] = upright
    assert results[None] == 0                          # never caught
    assert results[physics.VELOCITY_FILTER] > 1200     # caught within 3 s, held since
