"""The thesis's stabilisation result at reduced budget: TRPO (config trpoSwingup) on
CartpoleStabShort-v0 is close to perfect after about 400 epochs in the thesis. Here TRPO
trains on ``--plants`` in-process plants (``transport=local``) until an epoch's mean return
reaches ``--target`` of the maximum (20000) or ``--max-epochs`` epochs have run; then the
deterministic policy is evaluated on ``--eval-episodes`` episodes.

Per seed it records the epochs, samples and wall time to the target and the mean return
of every epoch. Runs are merged into ``benchmarks/results/stab_reproduction.json`` by
(seed, plants, target, max_epochs), so seeds can be run in separate invocations (e.g. in
the background) and accumulate. One torch thread.

    .venv/bin/python benchmarks/stab_reproduction.py --seeds 0      # about 2-4 minutes
    .venv/bin/python benchmarks/stab_reproduction.py --quick        # 5 epochs, a smoke run
"""
import argparse
import json
import sys
import time

import common

ALGO = "trpo"
TASK = "CartpoleStabShort-v0"
THESIS = "TRPO close to perfect on CartpoleStabShort-v0 after about 400 epochs (thesis ch. 7)"
RESULT_NAME = "stab_reproduction"
PROGRESS_EVERY = 10


def train_to_target(seed, plants, target, max_epochs):
    """Train until an epoch's mean return fraction ≥ ``target`` (or ``max_epochs``);
    returns (agent, env spec, run record)."""
    from cartpole_sim.plant_client import make_task_env
    config = common.load_config(ALGO)
    env = make_task_env(TASK, common.plant_names(plants), "local", seed)
    agent = common.make_agent(ALGO, config, env, seed)
    curve, total_samples, reached = [], 0, None
    start = time.perf_counter()
    for epoch in range(1, max_epochs + 1):
        result = agent.run_epoch(env)
        total_samples += result.samples
        fraction = float(env.spec.fraction_of_max(result.episode_returns.mean()))
        curve.append({"epoch": epoch, "return_mean": round(float(result.episode_returns.mean()), 2),
                      "fraction": round(fraction, 5), "samples": int(result.samples),
                      "total_samples": total_samples,
                      "wall_time": round(time.perf_counter() - start, 2)})
        if epoch % PROGRESS_EVERY == 0 or fraction >= target:
            print(f"  seed {seed} epoch {epoch}: return {curve[-1]['return_mean']:.0f} "
                  f"({fraction:.3f} of max), {total_samples} samples, "
                  f"{curve[-1]['wall_time']:.0f} s", flush=True)
        if fraction >= target:
            reached = curve[-1]
            break
    run = {"seed": seed, "plants": plants, "target": target, "max_epochs": max_epochs,
           "config": config["name"], "reached_target": reached is not None,
           "epochs": reached["epoch"] if reached else None,
           "samples": reached["total_samples"] if reached else None,
           "wall_time": reached["wall_time"] if reached else None,
           "epochs_run": len(curve), "samples_run": total_samples,
           "wall_time_run": curve[-1]["wall_time"] if curve else 0.0,
           "best_fraction": max(point["fraction"] for point in curve),
           "final_fraction": curve[-1]["fraction"], "curve": curve}
    return agent, env.spec, run


def merge_runs(new_runs):
    """The runs already in the result file that ``new_runs`` do not replace, plus these."""
    path = common.RESULTS_DIR / f"{RESULT_NAME}.json"
    key = lambda run: (run["seed"], run["plants"], run["target"], run["max_epochs"])  # noqa: E731
    replaced = {key(run) for run in new_runs}
    try:
        old_runs = json.loads(path.read_text())["runs"]
    except (OSError, ValueError, KeyError):
        old_runs = []
    kept = [run for run in old_runs if key(run) not in replaced]
    return sorted(kept + new_runs, key=key)


def summary(runs):
    """Medians over the runs that reached the target, and how many did."""
    reached = [run for run in runs if run["reached_target"]]
    return {"runs": len(runs), "reached_target": len(reached),
            "median_epochs": common.median([r["epochs"] for r in reached]),
            "median_samples": common.median([r["samples"] for r in reached]),
            "median_wall_time": common.median([r["wall_time"] for r in reached])}


def print_runs(runs):
    headers = ("seed", "plants", "target", "reached", "epochs", "samples", "wall s",
               "best", "eval mean")
    rows = [(r["seed"], r["plants"], r["target"], "yes" if r["reached_target"] else "no",
             r["epochs"] if r["reached_target"] else f">{r['epochs_run']}",
             r["samples"] or r["samples_run"], f"{r['wall_time'] or r['wall_time_run']:.0f}",
             f"{r['best_fraction']:.3f}", f"{r['eval_fraction_mean']:.3f}") for r in runs]
    print()
    common.print_table(headers, rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--plants", type=int, default=4, help="in-process plants (4)")
    parser.add_argument("--target", type=float, default=0.99,
                        help="epoch mean return as a fraction of the maximum (0.99)")
    parser.add_argument("--max-epochs", type=int, default=200)
    parser.add_argument("--eval-episodes", type=int, default=4)
    parser.add_argument("--quick", action="store_true", help="5 epochs, no JSON (smoke run)")
    args = parser.parse_args(argv)
    if args.quick:
        args.max_epochs = 5
    common.use_one_thread()
    load_before = common.load_average()
    runs = []
    for seed in args.seeds:
        agent, spec, run = train_to_target(seed, args.plants, args.target, args.max_epochs)
        returns = common.evaluate_policy(
            TASK, lambda obs: agent.act_deterministic(obs[None])[0], args.eval_episodes)
        run["eval_returns"] = [round(r, 2) for r in returns]
        run["eval_fraction_mean"] = round(
            float(spec.fraction_of_max(sum(returns) / len(returns))), 5)
        run["command"] = common.command_line(__file__, argv)
        run["load_average_1min_before"], run["load_average_1min_after"] = (
            load_before, common.load_average())
        runs.append(run)
        load_before = common.load_average()
    print_runs(runs)
    if args.quick:
        return 0
    all_runs = merge_runs(runs)
    result = {"benchmark": RESULT_NAME, "algo": ALGO, "task": TASK, "transport": "local",
              "thesis": THESIS, "max_return": 20000.0,
              "summary": summary(all_runs), "runs": all_runs}
    common.write_results(RESULT_NAME, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
