"""``ros2 run cartpole_sim controller``: the classical swing-up + LQR controller driving a
plant (sim or bridge, lockstep or realtime) over ROS, with progress, through the same task
env the agents use (so its returns are the task's returns; on a realtime plant each
episode's line adds the deadline misses, docs/realtime.md).

Parameters: ``task`` (default ``CartpoleSwingShort-v0``), ``episodes`` (1), ``namespace``
(the plant's, ``/cartpole``), ``seed`` (the plant is reseeded with it), ``model`` (the
physics the controller's LQR is designed for), ``timeout`` (s), ``progress_period``
(seconds of plant time between progress lines), ``velocity_filter`` (rad/s of the plant's
velocity filter, which the controller undoes; 0: exact velocities, the sim's; 50 for the
real robot, whose server filters them with 50/(s+50)).
"""
import math

from cartpole_sim import physics, tasks
from cartpole_sim.controller import SwingUpBalanceController, drive_episode
from cartpole_sim.ros_common.params import (EPISODES_MAX, SEED_MAX, TIMEOUT_MAX, ParamSpec,
                                            declare_parameters)
from cartpole_sim.ros_common.process import run_job
from cartpole_sim.plant_client import make_task_env, timing_summary
from cartpole_sim.plant_names import parse_plants

CARTPOLE_TASKS = tuple(t for t, spec in tasks.TASKS.items() if spec.plant == "cartpole")
PARAMETERS = (
    ParamSpec("task", "CartpoleSwingShort-v0", str, choices=CARTPOLE_TASKS),
    ParamSpec("episodes", 1, int, minimum=1, maximum=EPISODES_MAX),
    ParamSpec("namespace", "/cartpole", str),
    ParamSpec("seed", 0, int, minimum=0, maximum=SEED_MAX),
    ParamSpec("model", "quanser_v19", str, choices=physics.MODELS),
    ParamSpec("timeout", 10.0, float, minimum=0.0, exclusive_minimum=True, maximum=TIMEOUT_MAX),
    ParamSpec("progress_period", 2.0, float, minimum=0.0, exclusive_minimum=True,
              maximum=TIMEOUT_MAX),
    ParamSpec("velocity_filter", 0.0, float, minimum=0.0, maximum=1e4),
)


def control(node, executor):
    params = declare_parameters(node, PARAMETERS)
    env = make_task_env(params["task"], parse_plants(params["namespace"]), "ros",
                        params["seed"], node, executor, timeout=params["timeout"])
    controller = SwingUpBalanceController(physics.cartpole_params(params["model"]),
                                          velocity_filter=params["velocity_filter"] or None)
    progress_ticks = max(1, round(params["progress_period"] / physics.DT))
    print(f"controller: {params['task']} on {params['namespace']} ({env.plant.mode}), "
          f"{params['episodes']} episode(s)", flush=True)
    for episode in range(1, params["episodes"] + 1):
        next_report = [progress_ticks]

        def report(env, episode_return):
            ticks = int(env.elapsed[0])
            if ticks >= next_report[0]:
                x, theta = env.state[0, 0], env.state[0, 1]
                print(f"  t {ticks * physics.DT:5.1f} s  x {x:+.3f} m  "
                      f"pole {math.degrees(tasks.distance_from_upright(theta)):5.1f} deg "
                      f"from upright  {'balancing' if controller.balancing else 'swinging'}"
                      f"  return {episode_return:.0f}", flush=True)
                next_report[0] += progress_ticks

        result = drive_episode(env, controller, report)
        ending = "terminated" if result["terminated"] else "time limit"
        timing = f"; {timing_summary(env.plant)} so far" if env.plant.mode == "realtime" else ""
        print(f"episode {episode}: return {result['return']:.1f} ({result['fraction']:.3f} of "
              f"max), shadow {result['shadow_return']:.1f}, {result['ticks']} ticks, {ending}"
              f"{timing}", flush=True)
    return 0


def main(args=None):
    return run_job(control, "controller", "controller", args)
