"""Where one agent step over ROS goes: one lockstep sim (``ros2 run cartpole_sim sim``) on a
private domain, driven by ``cartpole_sim.plant_client.RemotePlants`` in this process.

- ``advance``: one command out and its ``hold_steps`` states back, at hold_steps 1 and 5
  (the thesis's action repeat), alternating rounds so drift hits both alike; their
  difference is what the 4 extra JointState messages of a 5-tick command cost.
- the same 5-tick step with the plant in-process (``VecTaskEnv`` on CartpoleStabShort-v0,
  physics and task together), the anchor of the ``transport=ros`` / ``local`` ratio.
- a cProfile of the 5-tick ``advance``: the time in ``spin_once`` (waiting for the sim:
  DDS both ways plus the sim's own work), in ``publish`` (a synchronous UDP send), and in
  this process's Python (decoding, checks).

    .venv/bin/python benchmarks/ros_step.py            # ~1 minute
"""
import argparse
import cProfile
import pstats
import sys
import tempfile
import time

import common


def per_call_us(function, calls):
    start = time.perf_counter()
    for _ in range(calls):
        function()
    return (time.perf_counter() - start) / calls * 1e6


def profile_advance(remote, calls):
    import numpy as np
    voltage = np.zeros(1)
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(calls):
        remote.advance(voltage, 5)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = sum(own for _, _, own, _, _ in stats.values())

    def own_time(name):
        return sum(own for (_, _, function), (_, _, own, _, _) in stats.items()
                   if name in function)
    spin, publish = own_time("spin_once"), own_time("publish_raw")
    return {"profiled_us_per_advance": round(total / calls * 1e6, 1),
            "spin_once_us": round(spin / calls * 1e6, 1),
            "publish_us": round(publish / calls * 1e6, 1),
            "python_us": round((total - spin - publish) / calls * 1e6, 1)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=3000, help="advances per round")
    parser.add_argument("--rounds", type=int, default=4, help="rounds per hold_steps")
    args = parser.parse_args(argv)
    import numpy as np

    from cartpole_sim import tasks
    from cartpole_sim.plant_client import RemotePlants
    common.use_one_thread()
    domain, _lock = common.acquire_ros_domain()
    load = common.load_average()
    rounds = {1: [], 5: []}
    with tempfile.TemporaryDirectory(prefix="ros_step_") as logs, \
            common.SimProcesses(1, domain, logs) as sims, \
            common.ros_client(domain) as (node, executor):
        sims.wait_ready()
        remote = RemotePlants(node, executor, common.plant_names(1), 10.0).connect()
        voltage = np.zeros(1)
        for _ in range(args.rounds):
            for hold in (1, 5):
                remote.configure("upright", hold, 0)
                remote.reset(np.array([0]))
                rounds[hold].append(per_call_us(lambda: remote.advance(voltage, hold),
                                                args.calls))
        remote.configure("upright", 5, 0)
        remote.reset(np.array([0]))
        profile = profile_advance(remote, args.calls)
        remote.destroy()
    local = tasks.VecTaskEnv("CartpoleStabShort-v0", 1, seed=0)
    local.reset()

    def local_step():
        _, _, terminated, truncated, _ = local.step(np.zeros(1))
        if terminated[0] or truncated[0]:
            local.reset()
    local_us = common.median([per_call_us(local_step, args.calls) for _ in range(args.rounds)])
    advance = {hold: round(common.median(values), 1) for hold, values in rounds.items()}
    print(f"advance, hold_steps 1: {advance[1]:.0f} µs (rounds "
          f"{', '.join(f'{v:.0f}' for v in rounds[1])})")
    print(f"advance, hold_steps 5: {advance[5]:.0f} µs (rounds "
          f"{', '.join(f'{v:.0f}' for v in rounds[5])})")
    print(f"4 extra states per command: {advance[5] - advance[1]:.0f} µs")
    print(f"in-process 5-tick env step: {local_us:.0f} µs")
    print("profiled 5-tick advance: " + ", ".join(f"{k} {v}" for k, v in profile.items()))
    common.write_results("ros_step", {
        "benchmark": "ros_step", "command": common.command_line(__file__, argv),
        "ros_domain": domain, "load_average_1min_before": load,
        "advance_us": advance, "advance_rounds_us": {str(k): [round(v, 1) for v in r]
                                                     for k, r in rounds.items()},
        "extra_states_us": round(advance[5] - advance[1], 1),
        "local_env_step_us": round(local_us, 1), "profile": profile})
    return 0


if __name__ == "__main__":
    sys.exit(main())
