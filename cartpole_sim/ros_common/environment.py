"""The ament prefix of the project's pip venv.

The ROS wheels' ament index (type support, message definitions, our own packages) finds
nothing without ``AMENT_PREFIX_PATH``. Entry points call :func:`ensure_ament_prefix_path`
before anything else; importing a package never changes the environment.
"""
import os
import sys


def ensure_ament_prefix_path(prefix=sys.prefix):
    """Put the venv prefix on AMENT_PREFIX_PATH. A no-op outside a venv (a ROS install's
    ``setup.bash`` has set it) and when it is there already."""
    if not os.path.isdir(os.path.join(prefix, "share", "ament_index")):
        return
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix] + paths)
