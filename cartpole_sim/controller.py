"""Classical baseline for the cart-pole tasks (DESIGN §4–§5): energy-pumping swing-up plus
discrete LQR balance, in plain Python and NumPy. ROS-free.

The controller acts like an agent: it reads the state every ``tasks.ACTION_REPEAT`` = 5
physics ticks (100 Hz) and its voltage is held for those ticks, clipped to ±5 V.

* **Balance** (|wrap(θ − π)| small): V = −K (x, wrap(θ − π), ẋ, θ̇), with K the infinite-
  horizon discrete LQR gain of the upright linearisation held over one control period.
* **Swing-up** (otherwise): Åström–Furuta energy pumping. The pole's energy in the cart's
  frame, E = ½ (J_p + m_p l_p²) θ̇² + m_p l_p g (1 − cos θ), obeys
  dE/dt = −θ̇ (m_p l_p cos θ ẍ + B_p θ̇) (the pole row of the equations of motion, the same
  in both models), so ẍ = −k (E_up − E) θ̇ cos θ drives E to E_up = 2 m_p l_p g. The cart is
  velocity-limited (0.66 m/s at 5 V: back-EMF and B_eq), so the law is used in its integrated
  form, a cart-velocity command v = −k (1 − E/E_up) sin θ (whose derivative is the
  acceleration law for slowly varying E), plus centring −k_x x, capped at the top speed and
  by a braking margin before a soft track limit. A one-period velocity servo turns it into
  volts through the cart row of the equations of motion.
* **Filtered velocities** (the real robot's, DESIGN §9: 50/(s+50)): with
  ``velocity_filter`` = ω_c the controller undoes the first-order lag before using them,
  v = v_f + v̇_f / ω_c (:func:`unfiltered_velocity`); without it, the lag (20 ms) makes the
  one-period servo overshoot and the swing-up never catches.
"""
import math

import numpy as np

from cartpole_sim import physics, tasks

CONTROL_TICKS = tasks.ACTION_REPEAT              # physics ticks per control step
CONTROL_PERIOD = CONTROL_TICKS * physics.DT      # 0.01 s
# LQR weights by Bryson's rule, 1 / (acceptable excursion)²: 0.1 m, 0.05 rad, 0.5 m/s,
# 1 rad/s, and the 5 V voltage limit.
STATE_WEIGHTS = (1 / 0.1 ** 2, 1 / 0.05 ** 2, 1 / 0.5 ** 2, 1 / 1.0 ** 2)
VOLTAGE_WEIGHT = 1 / tasks.MAX_VOLTAGE ** 2


def unfiltered_velocity(filtered, previous, corner, period=CONTROL_PERIOD):
    """The velocity before a first-order low-pass ω_c/(s+ω_c): v = v_f + v̇_f / ω_c, the
    filter's inverse, with v̇_f from two readings ``period`` apart (``previous`` None: the
    reading as it is)."""
    if previous is None:
        return filtered
    return filtered + (filtered - previous) / (period * corner)


def hold_discretisation(A, B, ticks=CONTROL_TICKS, dt=physics.DT):
    """(Φ, Γ) of s[k+1] = Φ s[k] + Γ V[k] for ṡ = A s + B V with V held for ``ticks``
    semi-implicit Euler ticks: exactly how the simulator integrates the linearised plant
    (velocities v ← v + dt (A_v s + B_v V), then positions q ← q + dt v)."""
    n = A.shape[0] // 2
    tick = np.eye(2 * n)
    tick[n:] += dt * A[n:]
    tick[:n] += dt * tick[n:]
    tick_input = np.zeros_like(B, dtype=float)
    tick_input[n:] = dt * B[n:]
    tick_input[:n] = dt * tick_input[n:]
    Phi, Gamma = np.eye(2 * n), np.zeros_like(tick_input)
    for _ in range(ticks):
        Phi, Gamma = tick @ Phi, tick @ Gamma + tick_input
    return Phi, Gamma


def solve_discrete_riccati(Phi, Gamma, Q, R, tol=1e-10, max_iterations=100_000):
    """P = Q + Φᵀ P Φ − Φᵀ P Γ (R + Γᵀ P Γ)⁻¹ Γᵀ P Φ, by iterating the Riccati recursion
    from P = Q until the relative change is below ``tol``."""
    P = Q
    for _ in range(max_iterations):
        gain = np.linalg.solve(R + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)
        P_next = Q + Phi.T @ P @ (Phi - Gamma @ gain)
        if np.max(np.abs(P_next - P)) <= tol * np.max(np.abs(P_next)):
            return P_next
        P = P_next
    raise RuntimeError(f"discrete Riccati iteration did not converge in {max_iterations} steps")


def discrete_lqr_gain(Phi, Gamma, Q, R):
    """K = (R + Γᵀ P Γ)⁻¹ Γᵀ P Φ: V = −K s minimises Σ sᵀ Q s + Vᵀ R V."""
    P = solve_discrete_riccati(Phi, Gamma, Q, R)
    return np.linalg.solve(R + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)


def max_cart_speed(params, voltage):
    """Steady cart speed at constant ``voltage`` (pole at rest): F(V, v) = B_eq v, so
    v = η_m V g_F / (B_eq + g_F K_g K_m / r_mp) with g_F the force gain (0.66 m/s at 5 V)."""
    return (params.eta_m * voltage * params.force_gain
            / (params.B_eq + params.force_gain * params.back_emf_gain))


class SwingUpBalanceController:
    """Energy-pumping swing-up with LQR catch and balance (module docstring).

    ``voltage(state)`` takes (x, θ, ẋ, θ̇), θ = 0 hanging and ±π upright, and returns the
    voltage to hold for the next control period. The controller keeps one bit of state,
    ``balancing``: it switches to LQR when |wrap(θ − π)| < ``catch_angle`` and back to
    swing-up beyond ``release_angle``; call :meth:`reset` between episodes.

    Swing-up gains were tuned on CartpoleSwingShort-v0 (both models, seeds 0–9) in the
    middle of the region where every run succeeds: changing any one of pump_gain,
    centring_gain, soft_cart_limit, braking_time or catch_angle by ±30 % still swings up
    and balances every run (docs/baseline.md).
    """

    def __init__(self, params=None, max_voltage=tasks.MAX_VOLTAGE,
                 state_weights=STATE_WEIGHTS, voltage_weight=VOLTAGE_WEIGHT,
                 pump_gain=7.0, centring_gain=3.0, soft_cart_limit=0.22, braking_time=0.12,
                 catch_angle=0.5, release_angle=0.9, velocity_filter=None):
        self.params = params or physics.cartpole_params()
        self.max_voltage = float(max_voltage)
        self.Phi, self.Gamma = hold_discretisation(*physics.upright_linearisation(self.params))
        self.gain = discrete_lqr_gain(self.Phi, self.Gamma, np.diag(state_weights),
                                      np.array([[voltage_weight]]))[0]
        self.pump_gain = pump_gain              # (m/s) per unit of relative energy deficit
        self.centring_gain = centring_gain      # (m/s) per m of cart offset
        self.soft_cart_limit = soft_cart_limit  # m, swing-up keeps the cart inside this
        self.braking_time = braking_time        # s, speed cap = distance to limit / this
        self.catch_angle = catch_angle          # rad from upright: LQR takes over
        self.release_angle = release_angle      # rad from upright: back to swing-up
        self.top_speed = max_cart_speed(self.params, self.max_voltage)
        p = self.params
        self.pole_inertia = p.J_p + p.m_p * p.l_p ** 2   # about the pivot
        self.gravity_torque = p.m_p * p.l_p * p.g
        self.upright_energy = 2.0 * self.gravity_torque
        self.velocity_filter = velocity_filter  # rad/s of the sensor's filter, or None
        self.balancing = False
        self._last_velocities = None

    def reset(self):
        """Forget the mode and the last reading: the next call decides afresh between
        swing-up and balance."""
        self.balancing = False
        self._last_velocities = None

    def pole_energy(self, theta, theta_dot):
        """E = ½ (J_p + m_p l_p²) θ̇² + m_p l_p g (1 − cos θ): 0 hanging at rest, E_up upright."""
        return (0.5 * self.pole_inertia * theta_dot * theta_dot
                + self.gravity_torque * (1.0 - math.cos(theta)))

    def balance_voltage(self, state):
        """V = −K (x, wrap(θ − π), ẋ, θ̇), unclipped."""
        x, theta, x_dot, theta_dot = state
        error = (x, physics.wrap_angle(theta - math.pi), x_dot, theta_dot)
        return -float(np.dot(self.gain, error))

    def swing_up_voltage(self, state):
        """Energy pumping as a cart-velocity command (module docstring), capped, then a
        one-period velocity servo; unclipped."""
        x, theta, x_dot, theta_dot = state
        deficit = 1.0 - self.pole_energy(theta, theta_dot) / self.upright_energy
        speed = -self.pump_gain * deficit * math.sin(theta) - self.centring_gain * x
        speed = min(max(speed, -self.top_speed), self.top_speed)
        speed = min(max(speed, -(self.soft_cart_limit + x) / self.braking_time),
                    (self.soft_cart_limit - x) / self.braking_time)
        return self.cart_voltage(x_dot, (speed - x_dot) / CONTROL_PERIOD)

    def cart_voltage(self, x_dot, x_ddot):
        """Voltage giving cart acceleration ``x_ddot`` by the cart row of DESIGN §4 with the
        pole's reaction left out: F = (J_eq + m_p) ẍ + B_eq ẋ, and F = g_F (η_m V − K_g K_m ẋ
        / r_mp) solved for V."""
        p = self.params
        force = (p.J_eq + p.m_p) * x_ddot + p.B_eq * x_dot
        return (force / p.force_gain + p.back_emf_gain * x_dot) / p.eta_m

    def voltage(self, state):
        """The voltage for ``state`` = (x, θ, ẋ, θ̇), clipped to ±``max_voltage``."""
        state = tuple(float(v) for v in state)
        if self.velocity_filter:
            velocities = state[2:]
            previous = self._last_velocities or (None, None)
            self._last_velocities = velocities
            state = state[:2] + tuple(unfiltered_velocity(v, p, self.velocity_filter)
                                      for v, p in zip(velocities, previous))
        distance = abs(physics.wrap_angle(state[1] - math.pi))
        if distance < self.catch_angle:
            self.balancing = True
        elif distance > self.release_angle:
            self.balancing = False
        volts = self.balance_voltage(state) if self.balancing else self.swing_up_voltage(state)
        return min(max(volts, -self.max_voltage), self.max_voltage)


def run_episode(task_id, seed, model="quanser_v19", controller=None):
    """One episode of cart-pole task ``task_id`` in ``tasks.VecTaskEnv(task_id, 1, seed)``
    driven by ``controller`` (a fresh :class:`SwingUpBalanceController` for the env's plant
    when None); see :func:`drive_episode` for the result."""
    env = tasks.VecTaskEnv(task_id, 1, seed, model=model)
    if env.spec.plant != "cartpole":
        raise ValueError(f"{task_id} is not a cart-pole task")
    return drive_episode(env, controller or SwingUpBalanceController(env.plant.params))


def drive_episode(env, controller, on_step=None):
    """One episode of a single-env cart-pole task env (in-process or plants over ROS),
    the controller reading the true state ``env.state[0]`` every step; ``on_step(env,
    episode_return)`` is called after each step (progress).

    Returns dict(return, fraction (of the task's max), shadow_return (dense 1 − cos θ),
    steps (agent steps), ticks (physics ticks), upright_tick (first tick at which the pole
    was within tasks.UPRIGHT_LIMIT of upright, None if never), terminated, truncated).
    """
    controller.reset()
    env.reset()
    episode_return = shadow_return = 0.0
    steps = 0
    upright_tick = None
    while True:
        state = env.state[0]
        if upright_tick is None and tasks.distance_from_upright(state[1]) <= tasks.UPRIGHT_LIMIT:
            upright_tick = int(env.elapsed[0])
        _, reward, terminated, truncated, info = env.step([controller.voltage(state)])
        episode_return += float(reward[0])
        shadow_return += float(info["shadow_reward"][0])
        steps += 1
        if on_step is not None:
            on_step(env, episode_return)
        if terminated[0] or truncated[0]:
            break
    return {"return": episode_return, "fraction": float(env.spec.fraction_of_max(episode_return)),
            "shadow_return": shadow_return, "steps": steps, "ticks": int(env.elapsed[0]),
            "upright_tick": upright_tick, "terminated": bool(terminated[0]),
            "truncated": bool(truncated[0])}
