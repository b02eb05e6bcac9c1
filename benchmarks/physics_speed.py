"""Physics speed: env-steps per second (physics ticks × envs / s) of the raw dynamics at
N = 1 (Python floats, :class:`physics.Cartpole`) and N = 64, 1024 (NumPy,
:class:`physics.CartpoleBatch`), and of the full task env (:class:`tasks.VecTaskEnv`, one
agent step = 5 ticks) at the same N for comparison. One process, one thread, no torch.

Prints a table and writes ``benchmarks/results/physics_speed.json``. Each figure is the
best and the median of ``--repeats`` timed runs of about ``--seconds`` each.
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from cartpole_sim import physics, tasks  # noqa: E402

SIZES = (1, 64, 1024)
TASK = "CartpoleSwingShort-v0"      # at 0 V the hanging pole never ends an episode early
TARGETS = {1: 1e5, 1024: 1e7}       # raw physics env-steps/s
CALIBRATION_CALLS = 100
RESULTS = Path(__file__).resolve().parent / "results" / "physics_speed.json"


def raw_physics_runner(n):
    """A function running ``count`` ticks of N raw cart-poles."""
    params = physics.cartpole_params()
    if n == 1:
        plant = physics.Cartpole(params, state=(0.0, 0.1, 0.0, 0.0))
        voltage = 1.0
    else:
        plant = physics.CartpoleBatch(n, params)
        plant.set_state(np.tile([0.0, 0.1, 0.0, 0.0], (n, 1)))
        voltage = np.ones(n)

    def run(count):
        for _ in range(count):
            plant.tick(voltage)
    return run


def task_env_runner(n):
    """A function running ``count`` agent steps of a :class:`tasks.VecTaskEnv` of N envs
    (``count`` stays below the horizon, so no episode ends)."""
    env = tasks.VecTaskEnv(TASK, n, seed=0)
    action = np.zeros(n)

    def run(count):
        env.reset()
        for _ in range(count):
            env.step(action)
    return run


def rates(run, per_call, seconds, repeats, limit=None):
    """Best and median of ``repeats`` rates (``per_call`` units per loop iteration of
    ``run``), each timed run sized to take about ``seconds`` (at most ``limit`` iterations)."""
    start = time.perf_counter()
    run(CALIBRATION_CALLS)
    per_iteration = (time.perf_counter() - start) / CALIBRATION_CALLS
    count = max(1, int(seconds / per_iteration))
    count = min(count, limit) if limit else count
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        run(count)
        samples.append(count * per_call / (time.perf_counter() - start))
    return {"best": max(samples), "median": statistics.median(samples), "iterations": count}


def measure(seconds, repeats):
    """The benchmark's figures as JSON-ready data."""
    repeat = tasks.get_task(TASK).action_repeat
    horizon = tasks.get_task(TASK).horizon_steps - 1
    physics_rows, task_rows = [], []
    for n in SIZES:
        physics_rows.append({"n": n, "path": "Cartpole (floats)" if n == 1 else "CartpoleBatch",
                             "env_steps_per_s": rates(raw_physics_runner(n), n, seconds, repeats)})
        steps = rates(task_env_runner(n), n, seconds, repeats, limit=horizon)
        task_rows.append({"n": n, "agent_steps_per_s": steps, "env_ticks_per_s": {
            "best": steps["best"] * repeat, "median": steps["median"] * repeat}})
    meets = {str(n): row["env_steps_per_s"]["median"] >= TARGETS[n]
             for n, row in zip(SIZES, physics_rows) if n in TARGETS}
    return {
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count()},
        "repeats": repeats,
        "physics": physics_rows,
        "task_env": {"task": TASK, "action_repeat": repeat, "rows": task_rows},
        "targets_env_steps_per_s": {str(n): t for n, t in TARGETS.items()},
        "meets_targets": meets,
    }


def format_table(result):
    lines = [f"{'N':>5} {'raw physics env-steps/s':>26} {'task env agent-steps/s':>24} "
             f"{'task env ticks/s':>18} {'raw/task':>9}",
             f"{'':>5} {'median (best)':>26} {'median (best)':>24} {'median':>18}"]
    for raw, task in zip(result["physics"], result["task_env"]["rows"]):
        r, t = raw["env_steps_per_s"], task["agent_steps_per_s"]
        ticks = task["env_ticks_per_s"]["median"]
        lines.append(f"{raw['n']:>5} {r['median']:>14.3g} ({r['best']:>9.3g}) "
                     f"{t['median']:>12.3g} ({t['best']:>9.3g}) {ticks:>18.3g} "
                     f"{r['median'] / ticks:>8.1f}x")
    lines.append("targets (raw, median): " + ", ".join(
        f"N={n}: {result['targets_env_steps_per_s'][n]:.0e} "
        f"{'met' if ok else 'MISSED'}" for n, ok in result["meets_targets"].items()))
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.2, help="length of one timed run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    result = measure(args.seconds, args.repeats)
    print(format_table(result))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
