"""What every quanser-im process sets before rclpy starts, and the environment of a run
that talks only to this machine.

- ``AMENT_PREFIX_PATH``: the ROS wheels' ament index (type support, message definitions,
  our own packages) finds nothing without the venv prefix on it.
- ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (unless already set): Fast DDS's shared-memory
  transport leaves its files in ``/dev/shm`` when a process dies without running its
  destructors (SIGKILL, a crash), and nothing can clean up after such a death. Over UDP
  there are no such files, and it is as fast for our messages (docs/reliability.md,
  "Shared memory"). A user who sets the variable keeps their choice.
- :func:`this_machine_only`: a ROS domain reached only over loopback UDP, by a Fast DDS
  profile. Not ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: rmw_fastrtps then replaces
  the transports with shared memory plus UDP, whatever the variable above says.

Entry points call :func:`prepare_environment` before anything else; importing a package
never changes the environment.
"""
import os
import sys

TRANSPORTS_VARIABLE = "FASTDDS_BUILTIN_TRANSPORTS"
DEFAULT_TRANSPORTS = "UDPv4"
LOOPBACK_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                "fastdds_localhost.xml")


def prepare_environment(prefix=sys.prefix):
    """Put the venv prefix on AMENT_PREFIX_PATH (a no-op outside a venv, where a ROS
    install's ``setup.bash`` has set it, and when it is there already) and choose Fast
    DDS's UDPv4 transport unless the user chose another."""
    if not os.environ.get(TRANSPORTS_VARIABLE):
        os.environ[TRANSPORTS_VARIABLE] = DEFAULT_TRANSPORTS
    if not os.path.isdir(os.path.join(prefix, "share", "ament_index")):
        return
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix] + paths)


def this_machine_only(domain):
    """Environment variables that put a process on ROS domain ``domain``, talking over
    loopback UDP only: it meets this machine's processes on that domain, never another
    machine's, and leaves no shared-memory file however it dies."""
    return {"ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
            "FASTDDS_DEFAULT_PROFILES_FILE": LOOPBACK_PROFILE}
