"""Realtime driving (issue 12): deadline misses per 10,000 plant ticks of each algorithm's
policy through a plant that ticks on its own.

For each algorithm (trpo, ppo, dqn, ddpg), a fresh agent of its default config, seeded,
acts deterministically (what ``ros2 run rl_agent run`` does) on CartpoleSwingShort-v0
through ``plant_client`` exactly as train, run and controller do: every 5th state is
answered, an answer sent after the plant's next decision state has arrived is a deadline
miss (docs/realtime.md). Episodes are reset when they end until ``--ticks`` plant ticks
are scored. Each condition (``--load``: that many busy-looping processes beside it, e.g.
both cores loaded) runs every algorithm on the same plant. Prints a table and writes
benchmarks/results/realtime_deadlines.json (``_bridge.json`` for the bridge).

Plant kinds (``--plant``) are the entries of :data:`PLANTS`: ``sim`` is the simulator in
``mode:=realtime``; ``bridge`` the hardware bridge in front of its physics-backed fake
device.

    .venv/bin/python benchmarks/realtime_deadlines.py [--plant sim] [--ticks 10000] \\
        [--load 0 2] [--algos trpo ppo dqn ddpg]
"""
import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

import numpy as np  # noqa: E402

TASK = "CartpoleSwingShort-v0"
SEED = 0
NAMESPACE = "/rt_bench"
PER_TICKS = 10_000
ALGOS = ("trpo", "ppo", "dqn", "ddpg")


@contextlib.contextmanager
def sim_plant(domain, folder):
    """One ``ros2 run cartpole_sim sim -p mode:=realtime`` on ``domain``; yields its
    namespace and stops it on exit."""
    from cartpole_sim.ros_common.environment import this_machine_only
    from cartpole_sim.ros_common.launch import ProcessGroup, ros2_command
    with ProcessGroup(dict(os.environ, **this_machine_only(domain), PYTHONUNBUFFERED="1",
                           RCUTILS_COLORIZED_OUTPUT="0")) as group:
        group.start_and_wait("sim", ros2_command(
            "cartpole_sim", "sim", "--ros-args", "-p", "mode:=realtime", "-r",
            f"__ns:={NAMESPACE}"), Path(folder) / "sim.log", r"ready:", common.SIM_READY_TIMEOUT)
        yield NAMESPACE


def bridge_plant(domain, folder):
    """The bridge in front of the physics-backed fake device (its first reset calibrates)."""
    return common.bridge_plant(domain, folder, NAMESPACE)


PLANTS = {"sim": sim_plant, "bridge": bridge_plant}


@contextlib.contextmanager
def cpu_load(processes):
    """``processes`` busy loops (other work on the machine) while the block runs."""
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
             for _ in range(processes)]
    try:
        yield
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


def measure(env, agent, ticks):
    """Drive ``env`` (one realtime plant) with ``agent``'s deterministic policy until
    ``ticks`` plant ticks are scored; the plant's counters over that stretch."""
    plants = env.plant
    before = (plants.deadline_misses, plants.answers, plants.state_gaps)
    obs, scored, episodes, policy_seconds = env.reset(), 0, 1, []
    start = time.perf_counter()
    while scored < ticks:
        thinking = time.perf_counter()
        action = agent.act_deterministic(obs)[:, 0]
        policy_seconds.append(time.perf_counter() - thinking)
        obs, _, terminated, truncated, info = env.step(action)
        scored += int(info["ticks"][0])
        if terminated[0] or truncated[0]:
            obs, episodes = env.reset(), episodes + 1
    wall = time.perf_counter() - start
    misses, answers, gaps = np.subtract(
        (plants.deadline_misses, plants.answers, plants.state_gaps), before).tolist()
    policy_ms = np.array(policy_seconds) * 1e3
    return {"ticks": scored, "answers": answers, "deadline_misses": misses,
            "misses_per_10k_ticks": round(misses * PER_TICKS / scored, 1),
            "missed_fraction": round(misses / answers, 4), "state_gaps": gaps,
            "episodes": episodes, "wall_s": round(wall, 2),
            "plant_time_per_wall": round(scored * 0.002 / wall, 3),
            "policy_ms_p50": round(float(np.percentile(policy_ms, 50)), 3),
            "policy_ms_p99": round(float(np.percentile(policy_ms, 99)), 3)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=sorted(PLANTS), default="sim")
    parser.add_argument("--ticks", type=int, default=PER_TICKS)
    parser.add_argument("--load", type=int, nargs="+", default=[0, 2],
                        help="busy-looping processes beside the run, one condition each")
    parser.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    args = parser.parse_args(argv)
    common.use_one_thread()
    from cartpole_sim.plant_client import make_task_env
    from rl_agent import config as configs
    results = []
    domain, lock = common.acquire_ros_domain()
    with lock, tempfile.TemporaryDirectory() as folder, \
            PLANTS[args.plant](domain, folder) as namespace, \
            common.ros_client(domain) as (node, executor):
        env = make_task_env(TASK, [namespace], "ros", SEED, node, executor, timeout=30.0)
        for load in args.load:
            with cpu_load(load):
                for algo in args.algos:
                    config = configs.load(configs.DEFAULT_CONFIGS[algo])
                    agent = common.make_agent(algo, config, env, SEED)
                    row = {"plant": args.plant, "load_processes": load, "algo": algo,
                           "config": config["name"], **measure(env, agent, args.ticks),
                           "load_average_1min": common.load_average()}
                    results.append(row)
                    print(f"{algo} load {load}: {row['deadline_misses']} misses in "
                          f"{row['answers']} answers", flush=True)
        env.plant.destroy()
    common.print_table(
        ["plant", "load", "algo", "misses/10k ticks", "misses", "answers", "gaps",
         "policy p50 ms", "p99 ms", "plant s / wall s"],
        [[r["plant"], r["load_processes"], r["algo"], f"{r['misses_per_10k_ticks']:.1f}",
          r["deadline_misses"], r["answers"], r["state_gaps"], f"{r['policy_ms_p50']:.2f}",
          f"{r['policy_ms_p99']:.2f}", f"{r['plant_time_per_wall']:.3f}"] for r in results])
    common.write_results("realtime_deadlines" + ("" if args.plant == "sim" else f"_{args.plant}"), {
        "what": f"deadline misses of each algorithm's fresh deterministic policy on {TASK} "
                "through one plant in realtime mode (500 Hz, an answer every 5 ticks, due "
                "within 10 ms), driven by plant_client in this process",
        "command": common.command_line(__file__, argv), "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
