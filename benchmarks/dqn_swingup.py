"""The thesis's swing-up claim at reduced budget: DQN (dqnswingupRARE, unchanged) on
CartpoleSwingShort-v0 reaches swing-up and balance (thesis §6.2, figure 6.2: ~7000 of
~10000 after 1500 epochs, i.e. ~0.7 of the maximum; our raw maximum is 20000, V19's scale).

One plant in-process (as the thesis: one episode per epoch), seed 0, one torch thread,
the library's Trainer (run directory with a checkpoint every epoch, so a stopped run
resumes: run the same command again). Stops after ``--epochs`` epochs or ``--minutes`` of
wall time, whichever comes first. Every ``--eval-every`` epochs the greedy policy
(``act_deterministic``) plays ``--eval-episodes`` episodes from fixed start states
(seed 10000); that time is excluded from the reported training wall time. The JSON
(``benchmarks/results/dqn_swingup.json``) is rewritten every minute, so a long run in the
background leaves its curve behind even if killed.

    nohup .venv/bin/python benchmarks/dqn_swingup.py --minutes 20 > /tmp/dqn_swingup.log &
    .venv/bin/python benchmarks/dqn_swingup.py --quick        # 5 epochs, a smoke run
"""
import argparse
import sys
import time
from pathlib import Path

import common
import numpy as np

TASK = "CartpoleSwingShort-v0"
CONFIG = "dqnswingupRARE"
EVAL_SEED = 10_000
THESIS_FRACTION = 0.7          # ~7000 of ~10000


class BudgetSpent(Exception):
    pass


def greedy_returns(agent, episodes):
    """Returns of ``episodes`` greedy episodes, side by side, from the start states of
    ``VecTaskEnv(TASK, episodes, seed=EVAL_SEED)`` (the same every time)."""
    from cartpole_sim import tasks
    from rl_agent.algorithms.rollout import collect_episodes
    env = tasks.VecTaskEnv(TASK, episodes, seed=EVAL_SEED)
    rollout = collect_episodes(env, lambda obs: (agent.act_deterministic(obs),
                                                 np.zeros(len(obs))), episodes)
    return rollout.episode_returns.tolist()


def summarise(curve, evals):
    """Headline figures of the run so far."""
    fractions = np.array([row["return_fraction"] for row in curve])

    def first(threshold):
        hits = np.flatnonzero(fractions >= threshold)
        if not len(hits):
            return None
        row = curve[int(hits[0])]
        return {"epoch": row["epoch"], "samples": row["total_samples"],
                "train_wall_s": row["train_wall_s"]}

    last = curve[-50:]
    return {
        "epochs": len(curve), "samples": curve[-1]["total_samples"],
        "train_wall_s": curve[-1]["train_wall_s"],
        "best_training_return": float(max(row["return_mean"] for row in curve)),
        "median_training_return_last_50": float(np.median([r["return_mean"] for r in last])),
        "median_fraction_last_50": float(np.median([r["return_fraction"] for r in last])),
        "first_epoch_fraction_0.5": first(0.5), "first_epoch_fraction_0.7": first(0.7),
        "first_epoch_fraction_0.9": first(0.9),
        "best_greedy_eval_return": max((e["return_mean"] for e in evals), default=None),
        "last_greedy_eval_return": evals[-1]["return_mean"] if evals else None,
    }


def previous_evals(curve):
    """(evaluations, [their time]) of the earlier session of a resumed run, from its JSON;
    corrects the curve's training wall time by the evaluation time spent before."""
    import json
    path = common.RESULTS_DIR / "dqn_swingup.json"
    try:
        document = json.loads(path.read_text())
    except (OSError, ValueError):
        return [], [0.0]
    last = curve[-1]["epoch"]
    earlier = {row["epoch"]: row["train_wall_s"] for row in document.get("curve", [])}
    spent = 0.0
    for row in curve:
        if row["epoch"] in earlier:
            spent = row["wall_time"] - earlier[row["epoch"]]
            row["train_wall_s"] = earlier[row["epoch"]]
    return [e for e in document.get("evals", []) if e["epoch"] <= last], [spent]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--epochs", type=int, default=1500)
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plants", type=int, default=1)
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--run-dir", default="/tmp/quanser_im_dqn_swingup",
                        help="run directory (resumed when it exists)")
    parser.add_argument("--quick", action="store_true", help="5 epochs, no JSON")
    args = parser.parse_args(argv)
    if args.quick:
        args.epochs, args.eval_every, args.run_dir = 5, 5, args.run_dir + "_quick"
    common.use_one_thread()

    from cartpole_sim import tasks
    from rl_agent import config as configs
    from rl_agent.run_dir import RunDir
    from rl_agent.trainer import Trainer
    config = configs.load(CONFIG)
    env = tasks.VecTaskEnv(TASK, args.plants, seed=args.seed)
    agent = common.make_agent("dqn", config, env, args.seed)
    run_dir = RunDir(args.run_dir)
    run_dir.describe({"algo": "dqn", "task": TASK, "config": config, "seed": args.seed,
                      "transport": "local", "plants": common.plant_names(args.plants)})
    # a resumed run: earlier epochs from the metrics, earlier evaluations (and the
    # training wall time net of them) from the JSON it wrote
    curve = [dict(r, train_wall_s=r["wall_time"]) for r in run_dir.read_metrics()]
    evals, eval_time = previous_evals(curve) if curve and not args.quick else ([], [0.0])
    started = time.monotonic()
    last_write = [started]
    load_before = common.load_average()

    def write():
        if args.quick or not curve:
            return
        common.write_results("dqn_swingup", {
            "benchmark": "dqn_swingup", "task": TASK, "config": CONFIG, "seed": args.seed,
            "plants": args.plants, "thesis": {"epochs": 1500, "fraction": THESIS_FRACTION},
            "command": "python " + " ".join([str(Path(sys.argv[0]).as_posix())] + sys.argv[1:]),
            "load_average_1min_before": load_before, "summary": summarise(curve, evals),
            "evals": evals,
            "curve": [{k: row[k] for k in ("epoch", "total_samples", "train_wall_s",
                                           "return_mean", "return_fraction",
                                           "episode_length_mean", "loss", "q_mean")
                       if k in row} for row in curve]})
        last_write[0] = time.monotonic()

    def on_epoch(row):
        row = dict(row, train_wall_s=round(row["wall_time"] - eval_time[0], 2))
        curve.append(row)
        if row["epoch"] % args.eval_every == 0:
            start = time.monotonic()
            returns = greedy_returns(agent, args.eval_episodes)
            eval_time[0] += time.monotonic() - start
            evals.append({"epoch": row["epoch"], "total_samples": row["total_samples"],
                          "train_wall_s": row["train_wall_s"],
                          "return_mean": round(float(np.mean(returns)), 1),
                          "returns": [round(r, 1) for r in returns]})
            print(f"  greedy eval after epoch {row['epoch']}: {evals[-1]['returns']}",
                  flush=True)
        if time.monotonic() - last_write[0] > 60:
            write()
        if time.monotonic() - started > 60 * args.minutes:
            raise BudgetSpent

    trainer = Trainer(agent, env, run_dir, args.epochs, publish=on_epoch,
                      progress=lambda line: print(line, flush=True))
    try:
        trainer.run()
    except BudgetSpent:
        print(f"stopped after {args.minutes:g} minutes (epoch {trainer.epoch}); run again to "
              f"resume from {run_dir.path}", flush=True)
    write()
    summary = summarise(curve, evals)
    for key, value in summary.items():
        print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
