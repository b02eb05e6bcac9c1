"""Intrinsic-reward overhead (issue 5): wall time per sample with each method divided by
wall time per sample without, per algorithm, in-process and over ROS (the IM node).

Every run: CartpoleSwingShort-v0 (full-length episodes), 2 in-process plants, the thesis
config, seed 0, one torch thread; time = sampling + update + intrinsic of every epoch.
The thesis measured ×2 (Surprisal) and ×7 (Prediction Error) for DQN/DDPG; goal ≤ ×1.3.
``ratio`` compares two runs (on a shared machine, noisy); ``direct`` is the same run's
total time over its time without the intrinsic part, 1 / (1 − intrinsic share). Each
measurement is repeated (``--repeats``) and the medians are reported.

    python benchmarks/intrinsic_overhead.py [--epochs-on 2] [--epochs-off 10] [--repeats 3]
                                            [--no-ros]
"""
import argparse
import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

from cartpole_sim import tasks  # noqa: E402
from cartpole_sim.ros_common.environment import this_machine_only  # noqa: E402
from cartpole_sim.ros_common.launch import ros2_command  # noqa: E402
from rl_agent import config as configs  # noqa: E402
from rl_agent.algorithms.registry import ALGORITHM_CLASSES, ON_POLICY  # noqa: E402
from rl_agent.intrinsic import INTRINSIC_CHOICES as METHODS  # noqa: E402
from rl_agent.intrinsic import LocalIntrinsic  # noqa: E402

TASK = "CartpoleSwingShort-v0"


def seconds_per_sample(algo, method, epochs, intrinsic_factory):
    env = tasks.VecTaskEnv(TASK, 2, seed=0)
    config = configs.load(configs.DEFAULT_CONFIGS[algo])
    intrinsic = None if method == "none" else intrinsic_factory(method, env.spec.observation_size)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=0,
                                    intrinsic=intrinsic)
    seconds = samples = intrinsic_seconds = 0.0
    for epoch in range(epochs):
        if intrinsic is not None:
            intrinsic.set_epoch(epoch)
        result = agent.run_epoch(env)
        seconds += result.sample_time + result.update_time + result.intrinsic_time
        intrinsic_seconds += result.intrinsic_time
        samples += result.samples
    return seconds / samples, intrinsic_seconds / max(seconds, 1e-12), samples


@contextlib.contextmanager
def im_node(domain, method, agent_namespace, log_dir):
    env = dict(os.environ, **this_machine_only(domain))
    log = open(os.path.join(log_dir, f"im_{method}.log"), "wb")
    process = subprocess.Popen(ros2_command("intrinsic_reward", "node", "--ros-args", "-p",
                                            f"method:={method}", "-p", f"agent:={agent_namespace}"),
                               env=env, stdout=log, stderr=subprocess.STDOUT,
                               start_new_session=True)
    try:
        yield process
    finally:
        process.terminate()
        process.wait(30)
        log.close()


def repeated(repeats, algo, method, epochs, intrinsic_factory):
    """(median seconds per sample, median intrinsic share, samples, every share) over
    ``repeats`` identical runs (the same seed: the same samples, only the timing varies)."""
    runs = [seconds_per_sample(algo, method, epochs, intrinsic_factory) for _ in range(repeats)]
    shares = [run[1] for run in runs]
    return (statistics.median(run[0] for run in runs), statistics.median(shares), runs[0][2],
            shares)


def measure(algos, epochs_on, epochs_off, with_ros, repeats):
    rows = []
    local = lambda method, obs: LocalIntrinsic(method, obs, 1, seed=0)  # noqa: E731
    domain_lock = ros = None
    if with_ros:
        domain, domain_lock = common.acquire_ros_domain()
        ros = common.ros_client(domain, "overhead")
        node, executor = ros.__enter__()
    try:
        for algo in algos:
            epochs = epochs_on if algo in ON_POLICY else epochs_off
            base, _, base_samples, _ = repeated(repeats, algo, "none", epochs, local)
            for method in METHODS[1:]:
                per_sample, share, samples, shares = repeated(repeats, algo, method, epochs,
                                                              local)
                row = {"algo": algo, "method": method, "transport": "local",
                       "seconds_per_sample": per_sample, "baseline_seconds_per_sample": base,
                       "ratio": per_sample / base, "intrinsic_share": share,
                       "intrinsic_shares": shares, "samples": samples,
                       "baseline_samples": base_samples}
                rows.append(row)
                print(f"{algo:5s} {method:17s} local  ×{row['ratio']:.2f}", flush=True)
                if with_ros:
                    from rl_agent.intrinsic_ros import RosIntrinsic
                    with tempfile.TemporaryDirectory() as logs, \
                            im_node(domain, method, node.get_fully_qualified_name(), logs):
                        remote = lambda m, obs: RosIntrinsic(  # noqa: E731
                            node, executor, m, obs, 1, seed=0, timeout=60.0).connect()
                        per_sample, share, samples, shares = repeated(repeats, algo, method,
                                                                      epochs, remote)
                    rows.append({**row, "transport": "ros", "seconds_per_sample": per_sample,
                                 "ratio": per_sample / base, "intrinsic_share": share,
                                 "intrinsic_shares": shares, "samples": samples})
                    print(f"{algo:5s} {method:17s} ros    ×{per_sample / base:.2f}", flush=True)
    finally:
        if ros is not None:
            ros.__exit__(None, None, None)
            domain_lock.close()
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs-on", type=int, default=2, help="epochs for TRPO/PPO")
    parser.add_argument("--epochs-off", type=int, default=10, help="epochs for DQN/DDPG")
    parser.add_argument("--algos", nargs="+", default=list(ALGORITHM_CLASSES))
    parser.add_argument("--repeats", type=int, default=3,
                        help="identical runs per measurement; the medians are reported")
    parser.add_argument("--no-ros", action="store_true", help="skip the IM-node transport")
    args = parser.parse_args()
    common.use_one_thread()
    start = time.monotonic()
    rows = measure(args.algos, args.epochs_on, args.epochs_off, not args.no_ros,
                   args.repeats)
    for row in rows:
        row["direct_ratio"] = 1.0 / (1.0 - row["intrinsic_share"])
        row["direct_ratios"] = [1.0 / (1.0 - share) for share in row["intrinsic_shares"]]
    common.print_table(
        ("algo", "method", "transport", "ms/sample", "baseline", "ratio", "IM share", "direct"),
        [(r["algo"], r["method"], r["transport"], f"{1e3 * r['seconds_per_sample']:.3f}",
          f"{1e3 * r['baseline_seconds_per_sample']:.3f}", f"×{r['ratio']:.2f}",
          f"{r['intrinsic_share']:.0%}", f"×{r['direct_ratio']:.2f}") for r in rows])
    common.write_results("intrinsic_overhead", {
        "task": TASK, "rows": rows, "seconds": time.monotonic() - start,
        "command": common.command_line(__file__)})


if __name__ == "__main__":
    main()
