"""Training speed: agent steps (samples) per second of wall time for TRPO (trpoSwingup) and
PPO (ppoSwingupNormal3), in-process plants (``transport=local``) against sims in their own
processes over ROS 2 (``transport=ros``), with 1 and 2 plants, on CartpoleStabShort-v0 and
CartpoleSwingShort-v0.

Every cell runs ``--epochs`` epochs of the library's own :class:`rl_agent.trainer.Trainer`
(metrics and a checkpoint written every epoch, to a temporary run directory) on
``make_task_env(task, plants, transport, seed)``, same seed everywhere: with the same seed,
local and ros cells run the same episodes (checked: the ``same`` column). For ros, each
cell gets freshly started sims (``ros2 run cartpole_sim sim``) on a private ROS domain and
a fresh rclpy node of this process with ``process.make_executor()``.

Rates: ``sampling`` = samples / time collecting and ``train`` = samples / (collect +
update), each the median over the cell's epochs (of all ``--repeats`` rounds); ``wall`` =
a round's samples / its whole Trainer run (adds metrics and checkpoint writes), median
over rounds. One torch thread.

    .venv/bin/python benchmarks/train_speed.py            # 3-5 minutes on 2 shared cores
    .venv/bin/python benchmarks/train_speed.py --quick    # 1 epoch of 2 episodes per cell
"""
import argparse
import sys
import tempfile
import time

import common

ALGOS = ("trpo", "ppo")
TASKS = ("CartpoleStabShort-v0", "CartpoleSwingShort-v0")
TRANSPORTS = ("local", "ros")
PLANT_COUNTS = (1, 2)
QUICK = {"epochs": 1, "episodes_per_update": 2}
ROS_CELL_ATTEMPTS = 2


def train_cell(algo, env, config, seed, epochs):
    """Run ``epochs`` epochs of ``algo`` on ``env`` with the library's Trainer; (the
    per-epoch metrics rows, seconds the whole run took including metrics and checkpoints)."""
    from rl_agent.run_dir import RunDir
    from rl_agent.trainer import Trainer
    agent = common.make_agent(algo, config, env, seed)
    with tempfile.TemporaryDirectory(prefix="train_speed_") as out:
        trainer = Trainer(agent, env, RunDir(out), epochs, progress=lambda line: None)
        start = time.perf_counter()
        rows = trainer.run()
        return rows, time.perf_counter() - start


def epoch_rates(rows):
    """Per-epoch figures of one cell, from the Trainer's metrics rows."""
    epochs = []
    for row in rows:
        busy = row["sample_time"] + row["update_time"]
        epochs.append({
            "samples": row["samples"], "episodes": row["episodes"],
            "episode_length_mean": row["episode_length_mean"], "return_mean": row["return_mean"],
            "sample_time": round(row["sample_time"], 4),
            "update_time": round(row["update_time"], 4),
            "sampling_rate": round(common.rate(row["samples"], row["sample_time"]), 1),
            "train_rate": round(common.rate(row["samples"], busy), 1)})
    return epochs


def summarise(rounds):
    """A cell's figures over its rounds: median per-epoch rates, the median wall rate (all
    of a round's samples over its whole Trainer run: metrics and checkpoints included)."""
    epochs = [e for r in rounds for e in r["epochs"]]
    return {"sampling_rate": common.median([e["sampling_rate"] for e in epochs]),
            "train_rate": common.median([e["train_rate"] for e in epochs]),
            "wall_rate": common.median([r["wall_rate"] for r in rounds]),
            "samples": rounds[0]["samples"],
            "episode_length_mean": common.median([e["episode_length_mean"] for e in epochs]),
            "update_share": round(sum(e["update_time"] for e in epochs)
                                  / sum(e["sample_time"] + e["update_time"] for e in epochs), 3)}


def run_local(algo, task, plants, config, args):
    from cartpole_sim.plant_client import make_task_env
    env = make_task_env(task, common.plant_names(plants), "local", args.seed)
    return train_cell(algo, env, config, args.seed, args.epochs)


def run_ros(algo, task, plants, config, args, domain):
    """A ros cell: ``plants`` freshly started sims and a fresh node of this process (like a
    train node's first run). A cell whose plants do not answer at connection is started
    once more (``ROS_CELL_ATTEMPTS``); the failures are returned and recorded."""
    from cartpole_sim.plant_client import PlantTimeoutError, make_task_env
    failures = []
    for attempt in range(ROS_CELL_ATTEMPTS):
        with tempfile.TemporaryDirectory(prefix="train_speed_sims_") as logs, \
                common.SimProcesses(plants, domain, logs) as sims, \
                common.ros_client(domain, "train_speed") as (node, executor):
            sims.wait_ready()
            try:
                env = make_task_env(task, common.plant_names(plants), "ros", args.seed, node,
                                    executor)
            except PlantTimeoutError as error:
                failures.append(str(error))
                print(f"  connection failed (attempt {attempt + 1}): {error}", flush=True)
                continue
            try:
                return (*train_cell(algo, env, config, args.seed, args.epochs), failures)
            finally:
                env.plant.destroy()
    raise RuntimeError(f"{task} {algo} ros x{plants}: plants did not answer: {failures}")


def run_cell(cell, args, domain):
    """One round of a cell: its epochs, wall rate, connection failures and the load."""
    config = common.load_config(cell["algo"], **(
        {"episodes_per_update": args.episodes_per_update} if args.episodes_per_update else {}))
    load, failures = common.load_average(), []
    if cell["transport"] == "local":
        rows, seconds = run_local(cell["algo"], cell["task"], cell["plants"], config, args)
    else:
        rows, seconds, failures = run_ros(cell["algo"], cell["task"], cell["plants"], config,
                                          args, domain)
    epochs = epoch_rates(rows)
    samples = sum(e["samples"] for e in epochs)
    return {"seconds": round(seconds, 3), "samples": samples,
            "wall_rate": round(common.rate(samples, seconds), 1), "load_average_1min": load,
            "connection_failures": failures, "epochs": epochs}


def run_cells(args, domain):
    """Every (task, algo, transport, plants) cell asked for, ``--repeats`` rounds of all
    of them in turn (so drifting load on the shared cores hits every cell alike)."""
    cells = [{"algo": algo, "config": common.THESIS_CONFIGS[algo], "task": task,
              "transport": transport, "plants": plants,
              "episodes_per_update": args.episodes_per_update or
              common.load_config(algo)["episodes_per_update"], "rounds": []}
             for task in args.tasks for algo in args.algos
             for transport in args.transports for plants in args.plants]
    for repeat in range(args.repeats):
        for cell in cells:
            cell["rounds"].append(run_cell(cell, args, domain))
            latest = cell["rounds"][-1]["epochs"]
            print(f"  round {repeat + 1}: {cell['task']} {cell['algo']} {cell['transport']} "
                  f"x{cell['plants']}: {common.median([e['sampling_rate'] for e in latest]):,.0f}"
                  f" samples/s sampling, {common.median([e['train_rate'] for e in latest]):,.0f}"
                  " with updates", flush=True)
    for cell in cells:
        cell.update(summarise(cell["rounds"]))
        cell["connection_failures"] = [f for r in cell["rounds"] for f in r["connection_failures"]]
    return cells


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--epochs", type=int, default=2, help="epochs per cell (2)")
    parser.add_argument("--episodes-per-update", type=int, default=0,
                        help="episodes per epoch; 0 = the config's (trpo 10, ppo 8)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="rounds over all cells; figures are medians over them (1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--algos", nargs="+", default=ALGOS, choices=ALGOS)
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--transports", nargs="+", default=TRANSPORTS, choices=TRANSPORTS)
    parser.add_argument("--plants", nargs="+", type=int, default=PLANT_COUNTS)
    parser.add_argument("--quick", action="store_true",
                        help="1 epoch of 2 episodes per cell (a smoke run, about 1 minute)")
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    args = parser.parse_args(argv)
    if args.quick:
        args.epochs, args.episodes_per_update = QUICK["epochs"], QUICK["episodes_per_update"]
    common.use_one_thread()
    load_before, start = common.load_average(), time.monotonic()

    domain, _lock = common.acquire_ros_domain() if "ros" in args.transports else (None, None)
    cells = run_cells(args, domain)
    mark_same_episodes(cells)
    print_cells(cells)
    result = {"benchmark": "train_speed", "seed": args.seed, "epochs_per_cell": args.epochs,
              "repeats": args.repeats,
              "quick": args.quick, "command": common.command_line(__file__, argv),
              "seconds": round(time.monotonic() - start, 1),
              "load_average_1min_before": load_before, "cells": cells}
    if not args.no_write:
        common.write_results("train_speed", result)
    return 0


def mark_same_episodes(cells):
    """``same_as_local``: whether a ros cell's per-epoch returns and sample counts equal
    the local cell of the same algo, task and plant count (same seed, same episodes)."""
    local = {(c["algo"], c["task"], c["plants"]): c for c in cells if c["transport"] == "local"}
    for cell in cells:
        twin = local.get((cell["algo"], cell["task"], cell["plants"]))
        cell["same_as_local"] = None if twin is None or twin is cell else all(
            (a["samples"], a["return_mean"]) == (b["samples"], b["return_mean"])
            for mine, theirs in zip(cell["rounds"], twin["rounds"])
            for a, b in zip(mine["epochs"], theirs["epochs"]))


def print_cells(cells):
    headers = ("task", "algo", "transport", "plants", "ep/epoch", "ep len", "samples",
               "sampling/s", "train/s", "wall/s", "update %", "same")
    rows = [(c["task"].replace("Cartpole", "").replace("-v0", ""), c["algo"], c["transport"],
             c["plants"], c["episodes_per_update"], f"{c['episode_length_mean']:.0f}",
             c["samples"], f"{c['sampling_rate']:,.0f}", f"{c['train_rate']:,.0f}",
             f"{c['wall_rate']:,.0f}", f"{100 * c['update_share']:.0f}",
             {None: "", True: "yes", False: "NO"}[c["same_as_local"]]) for c in cells]
    print()
    common.print_table(headers, rows)
    for c in cells:
        for failure in c["connection_failures"]:
            print(f"retried {c['task']} {c['algo']} ros x{c['plants']} after: {failure}")


if __name__ == "__main__":
    sys.exit(main())
