"""Off-policy speed: samples per second and update time per sample of DQN (dqnswingupRARE)
and DDPG (ddpgswingupRARE), in-process plants (``transport=local``) against sims in their
own processes over ROS 2 (``transport=ros``), with 1 and 2 plants, on
CartpoleSwingShort-v0 (thesis configs unchanged: an update of 128 / 200 samples every
10 agent steps).

Every cell runs ``--epochs`` epochs (one episode per plant each) of the agent on
``make_task_env(task, plants, transport, seed)``, same seed everywhere (so local and ros
cells run the same episodes: the ``same`` column), then saves one checkpoint (the
replay buffer is part of it) to time it. For ros, each cell gets freshly started sims
(``ros2 run cartpole_sim sim``) on a private ROS domain (90–99 first) and this process's
own rclpy node. One torch thread.

Figures per cell, over all its epochs: ``sampling/s`` = samples / time acting and
stepping the plants (batched policy call, env step, buffer write); ``train/s`` = samples /
(that + update time); ``update us/sample`` = update time / samples; ``us/update`` =
update time / updates.

    .venv/bin/python benchmarks/off_policy_speed.py            # about 2 minutes on 2 cores
    .venv/bin/python benchmarks/off_policy_speed.py --quick    # 1 epoch per cell
"""
import argparse
import io
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import common

ALGOS = ("dqn", "ddpg")
CONFIGS = {"dqn": "dqnswingupRARE", "ddpg": "ddpgswingupRARE"}
TRANSPORTS = ("local", "ros")
PLANT_COUNTS = (1, 2)


def run_cell(algo, env, seed, epochs):
    """``epochs`` epochs of the thesis config on ``env``; the cell's figures."""
    import torch

    from rl_agent import config as configs
    agent = common.make_agent(algo, configs.load(CONFIGS[algo]), env, seed)
    rows = []
    for _ in range(epochs):
        result = agent.run_epoch(env)
        rows.append({"samples": result.samples, "return_mean": round(float(
            result.episode_returns.mean()), 3), "sample_time": result.sample_time,
            "update_time": result.update_time, "updates": int(result.statistics["updates"])})
    start = time.perf_counter()
    handle = io.BytesIO()
    torch.save(agent.state_dict(), handle)
    checkpoint_s = time.perf_counter() - start
    samples = sum(r["samples"] for r in rows)
    sample_time = sum(r["sample_time"] for r in rows)
    update_time = sum(r["update_time"] for r in rows)
    updates = sum(r["updates"] for r in rows)
    return {"samples": samples, "updates": updates,
            "sampling_rate": round(common.rate(samples, sample_time), 1),
            "train_rate": round(common.rate(samples, sample_time + update_time), 1),
            "update_us_per_sample": round(1e6 * update_time / samples, 1),
            "us_per_update": round(1e6 * update_time / updates, 1) if updates else None,
            "update_share": round(update_time / (sample_time + update_time), 3),
            "checkpoint_s": round(checkpoint_s, 4), "checkpoint_mb": round(
                handle.getbuffer().nbytes / 2 ** 20, 2),
            "epochs": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                       for r in rows]}


def run_ros(algo, task, plants, args, domain, node, executor):
    from cartpole_sim.plant_client import make_task_env
    with tempfile.TemporaryDirectory(prefix="off_policy_speed_sims_") as logs, \
            common.SimProcesses(plants, domain, logs) as sims:
        sims.wait_ready()
        env = make_task_env(task, common.plant_names(plants), "ros", args.seed, node, executor)
        try:
            return run_cell(algo, env, args.seed, args.epochs)
        finally:
            env.plant.destroy()


def run_cells(args, domain, node, executor):
    from cartpole_sim.plant_client import make_task_env
    cells = []
    for algo in args.algos:
        for transport in args.transports:
            for plants in args.plants:
                if transport == "local":
                    env = make_task_env(args.task, common.plant_names(plants), "local", args.seed)
                    figures = run_cell(algo, env, args.seed, args.epochs)
                else:
                    figures = run_ros(algo, args.task, plants, args, domain, node, executor)
                cell = {"algo": algo, "config": CONFIGS[algo], "task": args.task,
                        "transport": transport, "plants": plants, **figures}
                cells.append(cell)
                print(f"  {algo} {transport} x{plants}: {cell['sampling_rate']:,.0f} samples/s "
                      f"sampling, {cell['train_rate']:,.0f} with updates, "
                      f"{cell['update_us_per_sample']:.0f} us update per sample", flush=True)
    return cells


def mark_same_episodes(cells):
    """``same_as_local``: a ros cell's per-epoch samples and returns equal the local cell's."""
    local = {(c["algo"], c["plants"]): c for c in cells if c["transport"] == "local"}
    for cell in cells:
        twin = local.get((cell["algo"], cell["plants"]))
        cell["same_as_local"] = None if twin is None or twin is cell else all(
            (a["samples"], a["return_mean"]) == (b["samples"], b["return_mean"])
            for a, b in zip(cell["epochs"], twin["epochs"]))


def print_cells(cells):
    headers = ("algo", "transport", "plants", "samples", "updates", "sampling/s", "train/s",
               "update us/sample", "us/update", "update %", "ckpt s", "same")
    rows = [(c["algo"], c["transport"], c["plants"], c["samples"], c["updates"],
             f"{c['sampling_rate']:,.0f}", f"{c['train_rate']:,.0f}",
             f"{c['update_us_per_sample']:.0f}",
             "" if c["us_per_update"] is None else f"{c['us_per_update']:.0f}",
             f"{100 * c['update_share']:.0f}", f"{c['checkpoint_s']:.3f}",
             {None: "", True: "yes", False: "NO"}[c["same_as_local"]]) for c in cells]
    print()
    common.print_table(headers, rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--epochs", type=int, default=8, help="epochs per cell (8)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--task", default="CartpoleSwingShort-v0")
    parser.add_argument("--algos", nargs="+", default=ALGOS, choices=ALGOS)
    parser.add_argument("--transports", nargs="+", default=TRANSPORTS, choices=TRANSPORTS)
    parser.add_argument("--plants", nargs="+", type=int, default=PLANT_COUNTS)
    parser.add_argument("--quick", action="store_true", help="1 epoch per cell")
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    args = parser.parse_args(argv)
    if args.quick:
        args.epochs = 1
    common.use_one_thread()
    load_before, start = common.load_average(), time.monotonic()
    domain, _lock = common.acquire_ros_domain() if "ros" in args.transports else (None, None)
    client = common.ros_client(domain, "off_policy_speed") if domain else nullcontext((None, None))
    with client as (node, executor):
        cells = run_cells(args, domain, node, executor)
    mark_same_episodes(cells)
    print_cells(cells)
    result = {"benchmark": "off_policy_speed", "seed": args.seed, "task": args.task,
              "epochs_per_cell": args.epochs, "quick": args.quick,
              "command": "python " + " ".join([str(Path(sys.argv[0]).as_posix())] + sys.argv[1:]),
              "ros_domain": domain, "seconds": round(time.monotonic() - start, 1),
              "load_average_1min_before": load_before, "cells": cells}
    if not args.no_write:
        common.write_results("off_policy_speed", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
