"""What the number of parallel plants N does to learning, per sample: DQN (dqnswingupRARE)
and PPO (ppoSwingupNormal3) on CartpoleSwingShort-v0 at N = 1, 4, 16 in-process plants,
the same sample budget and seeds for every N.

What N changes: DQN's epoch is one episode per plant, run side by side with the same
network (updates stay one per 10 samples whatever N is); PPO collects
max(episodes_per_update = 8, N) episodes per update, so at N = 16 an update sees 16
episodes. Every ``--eval-every`` samples (at the end of the epoch that crosses it), the
deterministic policy is evaluated on ``--eval-episodes`` episodes from fixed starts
(``common.evaluate_policy``, seeds 10000, …; not counted as samples). The figure plots the
mean over seeds of these evaluations against samples; the table gives, per cell, the
final evaluation (mean and per seed), the training return of the last epochs, and the
wall time. Results depend only on the seeds (one torch thread), not on the machine's load,
except the wall times.

    .venv/bin/python benchmarks/plants_learning.py                    # ~25 minutes
    .venv/bin/python benchmarks/plants_learning.py --quick            # ~1 minute
"""
import argparse
import sys
import time

import common

CONFIGS = {"dqn": "dqnswingupRARE", "ppo": "ppoSwingupNormal3"}
TASK = "CartpoleSwingShort-v0"


def run_cell(algo, plants, seed, args):
    from cartpole_sim.plant_client import make_task_env
    from rl_agent import config as configs
    from rl_agent.algorithms.registry import ALGORITHM_CLASSES
    config = configs.load(CONFIGS[algo])
    if algo == "ppo":
        config = configs.override(config, {"episodes_per_update": max(
            config["episodes_per_update"], plants)})
    env = make_task_env(TASK, common.plant_names(plants), "local", seed)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=seed)

    def evaluation():
        returns = common.evaluate_policy(
            TASK, lambda obs: agent.act_deterministic(obs[None])[0], args.eval_episodes)
        return float(env.spec.fraction_of_max(sum(returns) / len(returns)))
    samples, next_eval, curve, training = 0, args.eval_every, [(0, evaluation())], []
    start = time.perf_counter()
    evaluating = 0.0
    while samples < args.samples:
        result = agent.run_epoch(env)
        samples += result.samples
        training.append((samples, float(env.spec.fraction_of_max(
            result.episode_returns.mean()))))
        if samples >= next_eval or samples >= args.samples:
            began = time.perf_counter()
            curve.append((samples, evaluation()))
            evaluating += time.perf_counter() - began
            next_eval = (samples // args.eval_every + 1) * args.eval_every
    tail = [f for s, f in training if s > 0.9 * samples] or [training[-1][1]]
    return {"algo": algo, "plants": plants, "seed": seed, "samples": samples,
            "episodes_per_update": config.get("episodes_per_update"),
            "evaluations": curve, "training": training,
            "final_evaluation": curve[-1][1], "best_evaluation": max(f for _, f in curve),
            "training_last_10_percent": sum(tail) / len(tail),
            "train_seconds": round(time.perf_counter() - start - evaluating, 1)}


def figure(cells, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    algos = sorted({c["algo"] for c in cells})
    fig, axes = plt.subplots(1, len(algos), figsize=(6 * len(algos), 4), squeeze=False)
    for ax, algo in zip(axes[0], algos):
        for plants in sorted({c["plants"] for c in cells}):
            runs = [c for c in cells if c["algo"] == algo and c["plants"] == plants]
            if not runs:
                continue
            grid = np.linspace(0, min(r["samples"] for r in runs), 50)
            curves = [np.interp(grid, *zip(*r["evaluations"])) for r in runs]
            ax.plot(grid, np.mean(curves, axis=0), label=f"N = {plants}")
        ax.set_title(f"{algo} on {TASK} (mean over seeds)")
        ax.set_xlabel("samples")
        ax.set_ylabel("deterministic return, fraction of max")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--plants", nargs="+", type=int, default=[1, 4, 16])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--samples", type=int, default=300_000, help="budget per run")
    parser.add_argument("--eval-every", type=int, default=25_000)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.samples, args.eval_every, args.seeds, args.plants = 10_000, 5_000, [0], [1, 4]
    common.use_one_thread()
    start = time.time()
    cells = []
    for algo in args.algos:
        for plants in args.plants:
            for seed in args.seeds:
                cells.append(run_cell(algo, plants, seed, args))
                c = cells[-1]
                print(f"  {algo} x{plants} seed {seed}: final evaluation "
                      f"{c['final_evaluation']:.3f} of max, best {c['best_evaluation']:.3f}, "
                      f"{c['samples']} samples in {c['train_seconds']} s", flush=True)
    rows = []
    for algo in args.algos:
        for plants in args.plants:
            runs = [c for c in cells if c["algo"] == algo and c["plants"] == plants]
            rows.append([algo, plants, runs[0]["episodes_per_update"] or "",
                         f"{sum(r['final_evaluation'] for r in runs) / len(runs):.3f}",
                         " / ".join(f"{r['final_evaluation']:.2f}" for r in runs),
                         f"{sum(r['best_evaluation'] for r in runs) / len(runs):.3f}",
                         f"{sum(r['training_last_10_percent'] for r in runs) / len(runs):.3f}",
                         f"{sum(r['train_seconds'] for r in runs) / len(runs):.0f}"])
    print()
    common.print_table(["algo", "N", "episodes/update", "final eval", "per seed", "best eval",
                        "training (last 10 %)", "train s"], rows)
    png = common.RESULTS_DIR / "plants_learning.png"
    figure(cells, png)
    print(f"wrote {png.relative_to(common.ROOT)}")
    common.write_results("plants_learning", {
        "benchmark": "plants_learning", "command": common.command_line(__file__, argv),
        "task": TASK, "samples_per_run": args.samples, "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes, "seconds": round(time.time() - start, 1),
        "cells": cells})
    return 0


if __name__ == "__main__":
    sys.exit(main())
