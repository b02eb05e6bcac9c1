"""Parallel sampling with in-process plants: samples/s with updates for each algorithm on
its thesis config at N = 1, 4, 16, 64 plants (``transport=local``), one torch thread, and
the cost per sample split into policy call, env step, update and intrinsic reward.

Each cell runs whole epochs of the agent on ``make_task_env(task, N plants, "local",
seed)`` until it has ``--samples`` samples (at least one epoch). TRPO/PPO collect
max(the config's episodes_per_update, N) episodes per epoch, so no plant idles; DQN/DDPG
run one episode per plant per epoch (their epoch). The env is wrapped to time its
``step`` and ``reset`` calls (``env step``); ``policy`` is the rest of the collecting time
(the batched policy call and the agent's bookkeeping); ``update`` and ``intrinsic`` are
the agent's own timers. Every figure is per sample, in µs. ``sampling ×`` and ``train ×``
compare with N = 1 of the same algorithm, in the same run.

    .venv/bin/python benchmarks/scaling.py                       # ~10 minutes
    .venv/bin/python benchmarks/scaling.py --quick               # ~1 minute
    .venv/bin/python benchmarks/scaling.py --intrinsic prediction_error
"""
import argparse
import sys
import time

import common

CONFIGS = {"trpo": "trpoSwingup", "ppo": "ppoSwingupNormal3", "dqn": "dqnswingupRARE",
           "ddpg": "ddpgswingupRARE"}
ON_POLICY = ("trpo", "ppo")
GOALS = {"trpo": ("sampling", 8.0), "ppo": ("sampling", 8.0), "dqn": ("train", 5.0),
         "ddpg": ("train", 5.0)}          # at N = 16 over N = 1 (issue 14)


class TimedEnv:
    """A VecTaskEnv that adds the time of its ``step`` and ``reset`` calls to ``seconds``."""

    def __init__(self, env):
        self.env, self.seconds = env, 0.0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _timed(self, method, args, kwargs):
        start = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start

    def step(self, *args, **kwargs):
        return self._timed(self.env.step, args, kwargs)

    def reset(self, *args, **kwargs):
        return self._timed(self.env.reset, args, kwargs)


def make_intrinsic(method, obs_size, seed):
    """The in-process source of ``-p intrinsic:=method -p intrinsic_transport:=local``."""
    if method == "none":
        return None
    from rl_agent.intrinsic import LocalIntrinsic
    return LocalIntrinsic(method, obs_size, 1, seed=seed, scale=0.5, decay=1.0,
                          normalise=False)


def run_cell(algo, plants, args):
    from cartpole_sim.plant_client import make_task_env
    from rl_agent import config as configs
    from rl_agent.algorithms.registry import ALGORITHM_CLASSES
    config = configs.load(CONFIGS[algo])
    if algo in ON_POLICY:
        config = configs.override(config, {"episodes_per_update": max(
            config["episodes_per_update"], plants)})
    env = TimedEnv(make_task_env(args.task, common.plant_names(plants), "local", args.seed))
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=args.seed,
                                    intrinsic=make_intrinsic(args.intrinsic,
                                                             env.spec.observation_size,
                                                             args.seed))
    samples = epochs = 0
    sample_time = update_time = intrinsic_time = 0.0
    start = time.perf_counter()
    while samples < args.samples or epochs == 0:
        result = agent.run_epoch(env)
        samples += result.samples
        epochs += 1
        sample_time += result.sample_time
        update_time += result.update_time
        intrinsic_time += result.intrinsic_time
    wall = time.perf_counter() - start
    env_time = env.seconds        # sample_time excludes update and intrinsic (their own timers)
    per_sample = 1e6 / samples
    return {
        "algo": algo, "config": CONFIGS[algo], "plants": plants, "epochs": epochs,
        "samples": samples, "episodes_per_update": config.get("episodes_per_update"),
        "sampling_rate": round(common.rate(samples, sample_time), 1),
        "train_rate": round(common.rate(samples, sample_time + update_time + intrinsic_time),
                            1),
        "wall_rate": round(common.rate(samples, wall), 1),
        "policy_us": round((sample_time - env_time) * per_sample, 2),
        "env_step_us": round(env_time * per_sample, 2),
        "update_us": round(update_time * per_sample, 2),
        "intrinsic_us": round(intrinsic_time * per_sample, 2),
    }


def add_ratios(cells):
    base = {c["algo"]: c for c in cells if c["plants"] == 1}
    for cell in cells:
        one = base.get(cell["algo"])
        cell["sampling_vs_1"] = round(cell["sampling_rate"] / one["sampling_rate"], 2) \
            if one else None
        cell["train_vs_1"] = round(cell["train_rate"] / one["train_rate"], 2) if one else None


def goals(cells):
    out = {}
    for algo, (kind, factor) in GOALS.items():
        cell = next((c for c in cells if c["algo"] == algo and c["plants"] == 16), None)
        if cell is not None and cell[f"{kind}_vs_1"] is not None:
            out[algo] = {"measure": f"{kind} rate at N = 16 over N = 1", "goal": factor,
                         "measured": cell[f"{kind}_vs_1"],
                         "met": cell[f"{kind}_vs_1"] >= factor}
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--plants", nargs="+", type=int, default=[1, 4, 16, 64])
    parser.add_argument("--samples", type=int, default=30000,
                        help="samples per cell, at least (whole epochs)")
    parser.add_argument("--task", default="CartpoleSwingShort-v0")
    parser.add_argument("--intrinsic", default="none",
                        choices=("none", "prediction_error", "surprisal"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="3000 samples, N = 1 and 16")
    args = parser.parse_args(argv)
    if args.quick:
        args.samples, args.plants = 3000, [1, 16]
    common.use_one_thread()
    load = common.load_average()
    start = time.time()
    cells = []
    for algo in args.algos:
        for plants in args.plants:
            cells.append(run_cell(algo, plants, args))
            c = cells[-1]
            print(f"  {algo} x{plants}: {c['sampling_rate']:,.0f} samples/s sampling, "
                  f"{c['train_rate']:,.0f} with updates ({c['samples']} samples)", flush=True)
    add_ratios(cells)
    print()
    common.print_table(
        ["algo", "N", "samples", "sampling/s", "×1", "train/s", "×1", "policy µs",
         "env step µs", "update µs", "intrinsic µs"],
        [[c["algo"], c["plants"], c["samples"], f"{c['sampling_rate']:,.0f}",
          c["sampling_vs_1"], f"{c['train_rate']:,.0f}", c["train_vs_1"], c["policy_us"],
          c["env_step_us"], c["update_us"], c["intrinsic_us"]] for c in cells])
    met = goals(cells)
    for algo, goal in met.items():
        print(f"goal {algo}: {goal['measure']} {goal['measured']} (goal ≥ {goal['goal']}): "
              f"{'met' if goal['met'] else 'NOT met'}")
    name = "scaling" if args.intrinsic == "none" else f"scaling_{args.intrinsic}"
    common.write_results(name, {
        "benchmark": "scaling", "command": common.command_line(__file__, argv),
        "task": args.task, "seed": args.seed, "intrinsic": args.intrinsic,
        "samples_per_cell": args.samples, "seconds": round(time.time() - start, 1),
        "load_average_1min_before": load, "machine": common.machine(), "cells": cells,
        "goals": met})
    return 0


if __name__ == "__main__":
    sys.exit(main())
