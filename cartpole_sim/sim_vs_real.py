"""Sim versus real (DESIGN §8): replay the voltages recorded on the real Quanser cart-pole
through the simulator's models and measure how far the simulated states land from the
recorded ones. ROS-free; the test and the benchmark both use :func:`compare_models`.

The recording, ``realData_230419.npz``, holds five swing-up rollouts at 500 Hz: ``s``
(5, 7501, 4) = (x, θ, ẋ, θ̇) in our convention (θ = 0 hanging, ±π upright, wrapped to
[-π, π)) and ``a`` (5, 7500, 1), the volts applied between consecutive states. Positions
are encoder counts (θ in steps of 2π/4096); velocities are the controller's filtered
estimates, not finite differences.

Three measures, each per state dimension, for each model and a zero-acceleration baseline:

- *open loop*: one replay per rollout from its first settled state (below), RMSE over the
  first 0.5 s, 1 s and the whole rollout. Open-loop errors grow until the pole's phase is
  lost; a θ RMSE near π/√3 ≈ 1.8 rad means no information is left.
- *ahead*: from every settled recorded state, the recorded voltages for h ticks, compared
  with the recorded state h ticks later (h = 1 is one-step prediction): the fairer check.
- *equation fit*: least squares of the equations of motion on the recorded states, with
  accelerations from the recorded velocities, beside the coefficients each model implies.

A rollout's recorded velocity can start from a stale filter state (rollout 1 starts at
θ̇ = −73 rad/s while θ barely moves). Each rollout is used from its *settled* tick on: the
tick after the last one whose velocities disagree with the positions' finite differences.
"""
import os
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from cartpole_sim import physics

DATA_FILE = "realData_230419.npz"
DATA_ENV_VAR = "QUANSER_IM_DATA"   # the file itself, or a folder holding it
REPO_ROOT = Path(__file__).resolve().parents[1]
UNITS = ("m", "rad", "m/s", "rad/s")
BASELINE = "zero_acceleration"
OPEN_LOOP_WINDOWS_S = (0.5, 1.0, None)      # None: the whole rollout
AHEAD_TICKS = (1, 5, 50, 250)               # 2 ms, one agent step, 0.1 s, 0.5 s
DIFFERENCE_TICKS = 10                       # 20 ms central differences (rates, settling)
# Filter lag keeps |recorded − finite-difference velocity| below 0.12 m/s and 1.5 rad/s in
# every clean stretch of the recording; a stale filter state is off by tens of rad/s.
VELOCITY_TOLERANCE = (0.5, 5.0)             # (ẋ m/s, θ̇ rad/s)


def data_file_location():
    """Where the recording is looked for: ``$QUANSER_IM_DATA`` when set (the file, or a
    folder holding it), else ``<repo>/data/realData_230419.npz`` (data/README.md)."""
    override = os.environ.get(DATA_ENV_VAR)
    if not override:
        return REPO_ROOT / "data" / DATA_FILE
    path = Path(override)
    return path / DATA_FILE if path.is_dir() else path


def find_data_file():
    """:func:`data_file_location` if the file exists there, else None."""
    path = data_file_location()
    return path if path.is_file() else None


@dataclass(frozen=True)
class Recording:
    """Real rollouts: ``states`` (R, T + 1, 4), ``voltages`` (R, T) with voltage k applied
    between states k and k + 1, and ``settled`` (R,), each rollout's first usable tick."""

    states: np.ndarray
    voltages: np.ndarray
    settled: np.ndarray

    @property
    def ticks(self):
        return self.voltages.shape[1]

    def settled_mask(self, length):
        """(R, length) True where tick index ≥ the rollout's settled tick."""
        return np.arange(length)[None, :] >= self.settled[:, None]


def load_recording(path):
    """Read the ``s``/``a`` arrays of a quanser_robots recording."""
    with np.load(path) as data:
        states = np.asarray(data["s"], dtype=np.float64)
        voltages = np.asarray(data["a"], dtype=np.float64)[..., 0]
    if states.shape[:2] != (voltages.shape[0], voltages.shape[1] + 1) or states.shape[2] != 4:
        raise ValueError(f"{path}: expected s (R, T + 1, 4) and a (R, T, 1), "
                         f"got {states.shape} and {voltages.shape + (1,)}")
    return Recording(states, voltages, settled_ticks(states))


def central_rates(values, ticks=DIFFERENCE_TICKS):
    """Rates of change along axis 1 by central differences over ``ticks`` ticks: entry j
    belongs to tick j + ticks // 2."""
    return (values[:, ticks:] - values[:, :-ticks]) / (ticks * physics.DT)


def settled_ticks(states, tolerance=VELOCITY_TOLERANCE):
    """Per rollout, the tick after the last one whose recorded velocities disagree with
    the :func:`central_rates` of the positions (0 when all agree)."""
    positions = states[..., :2].copy()
    positions[..., 1] = np.unwrap(positions[..., 1], axis=1)
    differences = central_rates(positions)
    half = DIFFERENCE_TICKS // 2
    recorded = states[:, half:half + differences.shape[1], 2:]
    disagree = (np.abs(differences - recorded) > np.asarray(tolerance)).any(axis=2)
    last = np.array([np.flatnonzero(row)[-1] if row.any() else -1 for row in disagree])
    return np.where(last < 0, 0, last + half + 1)


def zero_acceleration_tick(x, theta, x_dot, theta_dot, voltage):
    """The baseline: velocities held, positions integrated (no dynamics at all)."""
    dt = physics.DT
    return x + dt * x_dot, physics.wrap_angle(theta + dt * theta_dot), x_dot, theta_dot


def model_ticks():
    """{name: tick(x, θ, ẋ, θ̇, V) on arrays} for both models and the baseline."""
    ticks = {model: partial(physics.cartpole_tick, p=physics.cartpole_params(model), trig=np)
             for model in physics.MODELS}
    ticks[BASELINE] = zero_acceleration_tick
    return ticks


def simulate(tick, initial_states, voltages):
    """Yield the (…, 4) states after each tick, starting from ``initial_states`` (…, 4) and
    holding ``voltages[..., k]`` for tick k."""
    state = tuple(np.moveaxis(initial_states, -1, 0))
    for k in range(voltages.shape[-1]):
        state = tick(*state, voltages[..., k])
        yield np.stack(state, axis=-1)


def state_error(predicted, recorded):
    """predicted − recorded, with the angle difference wrapped to [-π, π)."""
    error = predicted - recorded
    error[..., 1] = physics.wrap_angle(error[..., 1])
    return error


def root_mean_square(errors):
    """(4,) RMSE over every axis but the last."""
    return np.sqrt(np.mean(np.reshape(errors, (-1, 4)) ** 2, axis=0))


def window_label(seconds):
    return "whole" if seconds is None else f"{seconds:g} s"


def ahead_label(ticks):
    return f"{ticks * physics.DT * 1000:g} ms"


def open_loop_errors(tick, recording, windows_s=OPEN_LOOP_WINDOWS_S):
    """{window: (4,) RMSE} of one replay per rollout from its settled state, pooled over
    the rollouts' first ``window`` seconds."""
    errors = []
    for rollout, start in enumerate(recording.settled):
        recorded = recording.states[rollout, start:]
        replay = np.array(list(simulate(tick, recorded[0], recording.voltages[rollout, start:])))
        errors.append(state_error(replay, recorded[1:]))
    result = {}
    for seconds in windows_s:
        ticks = None if seconds is None else round(seconds / physics.DT)
        result[window_label(seconds)] = root_mean_square(
            np.concatenate([error[:ticks] for error in errors]))
    return result


def ahead_errors(tick, recording, horizons=AHEAD_TICKS):
    """{horizon: (4,) RMSE} of predictions from every settled state k to state k + h, over
    the same starts for every horizon (those with k + max(h) in the rollout)."""
    longest = max(horizons)
    starts = recording.ticks + 1 - longest
    usable = recording.settled_mask(starts)
    windows = np.lib.stride_tricks.sliding_window_view(recording.voltages, longest, axis=1)
    predictions = simulate(tick, recording.states[:, :starts], windows[:, :starts])
    result = {}
    for h, predicted in enumerate(predictions, start=1):
        if h in horizons:
            error = state_error(predicted, recording.states[:, h:h + starts])
            result[ahead_label(h)] = root_mean_square(error[usable])
    return result


def fit_equations_of_motion(recording):
    """Least squares of both rows of the equations of motion on the settled recording:
    ``ẍ = c·(V, ẋ, cos θ θ̈, sin θ θ̇²)`` and ``θ̈ = c·(cos θ ẍ, θ̇, sin θ)``, accelerations
    from the recorded velocities. Returns {row: {"terms", "fit", "r2", model: coefficients}}
    as plain lists; the models differ only in the sign of the cart row's sin θ θ̇² term."""
    half = DIFFERENCE_TICKS // 2
    x_ddot = central_rates(recording.states[..., 2])
    theta_ddot = central_rates(recording.states[..., 3])
    centre = slice(half, half + x_ddot.shape[1])
    theta, x_dot, theta_dot = (recording.states[:, centre, i] for i in (1, 2, 3))
    voltage = recording.voltages[:, centre]
    usable = recording.settled_mask(x_ddot.shape[1])   # whole difference window settled
    cos, sin = np.cos(theta), np.sin(theta)
    rows = {
        "cart": (x_ddot, ("V", "x_dot", "cos_theta*theta_ddot", "sin_theta*theta_dot^2"),
                 (voltage, x_dot, cos * theta_ddot, sin * theta_dot ** 2)),
        "pole": (theta_ddot, ("cos_theta*x_ddot", "theta_dot", "sin_theta"),
                 (cos * x_ddot, theta_dot, sin)),
    }
    result = {}
    for row, (target, terms, features) in rows.items():
        design = np.stack([f[usable] for f in features], axis=1)
        coefficients, *_ = np.linalg.lstsq(design, target[usable], rcond=None)
        residual = target[usable] - design @ coefficients
        result[row] = {"terms": list(terms), "fit": coefficients.tolist(),
                       "r2": float(1.0 - residual.var() / target[usable].var())}
        for model in physics.MODELS:
            result[row][model] = implied_coefficients(physics.cartpole_params(model))[row].tolist()
    return result


def implied_coefficients(p):
    """The coefficients of :func:`fit_equations_of_motion`'s rows that parameters ``p``
    imply (the equations of DESIGN §4, each row solved for its own acceleration)."""
    c = p.coefficients
    return {
        "cart": np.array([c.force_gain * c.eta_m, -(c.force_gain * c.back_emf_gain + c.B_eq),
                          -c.m_p_l_p, c.centripetal]) / c.a11,
        "pole": np.array([-c.m_p_l_p, -c.B_p, -c.gravity_torque]) / c.a22,
    }


def compare_models(recording):
    """Every measure for every model and the baseline, as plain JSON-ready data."""
    report = {
        "rollouts": recording.states.shape[0],
        "ticks": recording.ticks,
        "dt": physics.DT,
        "settled_tick": recording.settled.tolist(),
        "signal_std": dict(zip(physics.STATE_NAMES, np.std(
            recording.states[recording.settled_mask(recording.ticks + 1)], axis=0).tolist())),
        "models": {},
        "equation_fit": fit_equations_of_motion(recording),
    }
    for name, tick in model_ticks().items():
        report["models"][name] = {
            measure: {label: dict(zip(physics.STATE_NAMES, rmse.tolist()))
                      for label, rmse in errors(tick, recording).items()}
            for measure, errors in (("open_loop", open_loop_errors), ("ahead", ahead_errors))}
    return report


def format_report(report):
    """The report as plain-text tables."""
    names = physics.STATE_NAMES
    header = f"{'model':<18} {'measure':<10} {'span':>7} " + " ".join(
        f"{f'{n} [{u}]':>14}" for n, u in zip(names, UNITS))
    lines = [f"sim vs real: {report['rollouts']} rollouts x {report['ticks']} ticks, "
             f"settled from ticks {report['settled_tick']}", "RMSE per state dimension", header,
             f"{'(signal std)':<18} {'':<10} {'':>7} "
             + " ".join(f"{report['signal_std'][n]:>14.4g}" for n in names)]
    for model, measures in report["models"].items():
        for measure, spans in measures.items():
            for span, errors in spans.items():
                lines.append(f"{model:<18} {measure:<10} {span:>7} "
                             + " ".join(f"{errors[n]:>14.4g}" for n in names))
    lines.append("equation-of-motion fit (recorded accelerations) vs model coefficients")
    for row, fit in report["equation_fit"].items():
        lines.append(f"  {row} row, R² = {fit['r2']:.3f}")
        for i, term in enumerate(fit["terms"]):
            lines.append(f"    {term:<24} fit {fit['fit'][i]:>9.4g}   "
                         + "   ".join(f"{m} {fit[m][i]:>9.4g}" for m in physics.MODELS))
    return "\n".join(lines)
