"""cartpole_sim: Quanser cart-pole physics, the thesis's tasks, and the simulator node."""
import os
import sys


def ensure_ament_prefix_path(prefix=sys.prefix):
    """Put the venv prefix on AMENT_PREFIX_PATH: the ROS wheels' ament index finds
    nothing (not even our own packages) without it. A no-op outside a venv."""
    if not os.path.isdir(os.path.join(prefix, "share", "ament_index")):
        return
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix] + paths)


ensure_ament_prefix_path()
