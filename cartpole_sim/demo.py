"""``ros2 run cartpole_sim demo``: the simulator and the classical controller as two
processes talking over ROS, supervised together (what ``make run`` starts).

Arguments are forwarded to the controller, e.g.
``ros2 run cartpole_sim demo --ros-args -p task:=CartpoleStabShort-v0 -p episodes:=2``.
"""
import sys

from cartpole_sim.ros_common.launch import ProcessGroup, ros2_command


def main(argv=None):
    controller_args = sys.argv[1:] if argv is None else list(argv)
    with ProcessGroup() as group:
        group.start("sim", ros2_command("cartpole_sim", "sim"))
        group.start("controller", ros2_command("cartpole_sim", "controller", *controller_args))
        return group.wait("controller")
