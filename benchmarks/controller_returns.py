"""Returns of the classical baseline (cartpole_sim.controller) on every cart-pole task.

Runs ``controller.run_episode`` for each cart-pole task id in ``tasks.TASKS``, each model
and seeds 0..N-1, prints a table and writes every episode plus per-(model, task) summaries
to benchmarks/results/controller_returns.json. About 0.25 s per episode on one core.

    .venv/bin/python benchmarks/controller_returns.py [--seeds 5] [--output PATH]
"""
import argparse
import json
import os
import platform
import time

import numpy as np

from cartpole_sim import controller, physics, tasks

DEFAULT_OUTPUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                              "controller_returns.json")


def cartpole_task_ids():
    return [task_id for task_id, spec in tasks.TASKS.items() if spec.plant == "cartpole"]


def summarise(episodes):
    """Mean, min and max of each number over the episodes of one (model, task)."""
    summary = {}
    for key in ("return", "fraction", "shadow_return", "ticks"):
        values = np.array([episode[key] for episode in episodes], dtype=float)
        summary[key] = {"mean": float(values.mean()), "min": float(values.min()),
                        "max": float(values.max())}
    upright = [episode["upright_tick"] for episode in episodes]
    summary["upright_tick_max"] = None if None in upright else max(upright)
    summary["terminated"] = sum(episode["terminated"] for episode in episodes)
    summary["truncated"] = sum(episode["truncated"] for episode in episodes)
    return summary


def format_table(rows):
    header = (f"{'model':<12} {'task':<32} {'return mean [min, max]':>28} {'fraction':>8} "
              f"{'shadow return':>13} {'ticks':>6} {'upright at':>10} {'term':>4}")
    lines = [header, "-" * len(header)]
    for row in rows:
        s = row["summary"]
        sparse = tasks.TASKS[row["task"]].sparse
        shadow = f"{s['shadow_return']['mean']:13.1f}" if sparse else f"{'-':>13}"
        upright = "never" if s["upright_tick_max"] is None else s["upright_tick_max"]
        lines.append(
            f"{row['model']:<12} {row['task']:<32} "
            f"{s['return']['mean']:9.1f} [{s['return']['min']:7.1f}, {s['return']['max']:7.1f}] "
            f"{s['fraction']['mean']:8.4f} {shadow} {s['ticks']['mean']:6.0f} {upright:>10} "
            f"{s['terminated']:4d}")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per task and model")
    parser.add_argument("--output", default=DEFAULT_OUTPUT)
    args = parser.parse_args()

    start = time.perf_counter()
    rows = []
    for model in physics.MODELS:
        for task_id in cartpole_task_ids():
            episodes = [dict(seed=seed, **controller.run_episode(task_id, seed, model))
                        for seed in range(args.seeds)]
            rows.append({"model": model, "task": task_id,
                         "max_return": tasks.TASKS[task_id].max_return,
                         "summary": summarise(episodes), "episodes": episodes})
    elapsed = time.perf_counter() - start

    print(format_table(rows))
    print(f"\n{len(rows) * args.seeds} episodes in {elapsed:.1f} s; max return "
          f"{tasks.DENSE_MAX * tasks.HORIZON_TICKS:.0f} (2 per tick, {tasks.HORIZON_TICKS} ticks)")
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    with open(args.output, "w") as f:
        json.dump({"command": f"benchmarks/controller_returns.py --seeds {args.seeds}",
                   "seeds": list(range(args.seeds)), "python": platform.python_version(),
                   "wall_seconds": elapsed, "results": rows}, f, indent=1)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
