"""What every quanser-im process sets before rclpy starts, and the environment of a run
that talks only to this machine.

- ``AMENT_PREFIX_PATH``: the ROS wheels' ament index (type support, message definitions,
  our own packages) finds nothing without the venv prefix on it.
- ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (unless already set): Fast DDS's shared-memory
  transport leaves its files in ``/dev/shm`` when a process dies without running its
  destructors (SIGKILL, a crash), and nothing can clean up after such a death. Over UDP
  there are no such files, and it is as fast for our messages (docs/reliability.md,
  "Shared memory"). A user who sets the variable keeps their choice.
- This machine only, unless the user set one of :data:`DISCOVERY_VARIABLES` (e.g.
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` for a multi-host run, kept as they set it):
  ``FASTRTPS_DEFAULT_PROFILES_FILE`` (the variable Fast DDS 2.14 reads) names the loopback
  profile, so no other machine can reach a running sim or bridge. Children inherit the
  environment, so every process of a run agrees.
- :func:`this_machine_only`: a ROS domain over loopback whatever the user set (tests,
  benchmarks, isolated runs). Loopback by the profile, not
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: rmw_fastrtps then replaces the transports
  with shared memory plus UDP, whatever the variable above says.
- :func:`add_profiles`: Fast DDS reads one profiles file; a process that needs profiles of
  its own (the recorder's readers) gets them in a file that also holds the loopback ones.

Entry points call :func:`prepare_environment` before anything else; importing a package
never changes the environment.
"""
import hashlib
import os
import re
import sys
import tempfile

TRANSPORTS_VARIABLE = "FASTDDS_BUILTIN_TRANSPORTS"
DEFAULT_TRANSPORTS = "UDPv4"
PROFILES_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"
LOOPBACK_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                "fastdds_localhost.xml")
# The user's choice of who a process discovers (ROS 2's and Fast DDS's own variables):
# any of them set (non-empty), the loopback default is left out.
DISCOVERY_VARIABLES = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS",
                       "ROS_DISCOVERY_SERVER", PROFILES_VARIABLE)


def prepare_environment(prefix=sys.prefix):
    """Put the venv prefix on AMENT_PREFIX_PATH (a no-op outside a venv, where a ROS
    install's ``setup.bash`` has set it, and when it is there already), choose Fast DDS's
    UDPv4 transport unless the user chose another, and this machine only unless the user
    chose who to discover."""
    if not os.environ.get(TRANSPORTS_VARIABLE):
        os.environ[TRANSPORTS_VARIABLE] = DEFAULT_TRANSPORTS
    if not any(os.environ.get(name) for name in DISCOVERY_VARIABLES):
        os.environ[PROFILES_VARIABLE] = LOOPBACK_PROFILE
    if not os.path.isdir(os.path.join(prefix, "share", "ament_index")):
        return
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix] + paths)


def this_machine_only(domain):
    """Environment variables that put a process on ROS domain ``domain``, talking over
    loopback UDP only: it meets this machine's processes on that domain, never another
    machine's, and leaves no shared-memory file however it dies. (The range overrides a
    user's ``LOCALHOST``, which would bring shared memory back; the profile keeps it to
    loopback.)"""
    return {"ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
            PROFILES_VARIABLE: LOOPBACK_PROFILE}


def add_profiles(profiles, name):
    """Point Fast DDS at a profiles file holding ``profiles`` (XML elements of a
    ``<profiles>``) and, in a run on this machine only, the loopback profile's elements:
    ``$TMPDIR/<name>-<digest of the content>.xml``, so that concurrent processes never
    overwrite each other's. Call it before rclpy starts. A profiles file the user chose
    is kept and ``profiles`` are left out (returns None); else returns the path."""
    chosen = os.environ.get(PROFILES_VARIABLE)
    if chosen and chosen != LOOPBACK_PROFILE:
        return None
    if chosen:
        with open(LOOPBACK_PROFILE, encoding="utf-8") as handle:
            loopback = re.search(r"<profiles[^>]*>(.*)</profiles>", handle.read(), re.S)
        profiles = loopback.group(1) + profiles
    text = ('<?xml version="1.0" encoding="UTF-8" ?>\n<profiles xmlns='
            f'"http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">{profiles}</profiles>\n')
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"{name}-{digest}.xml")
    partial = f"{path}.{os.getpid()}"
    with open(partial, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.replace(partial, path)
    os.environ[PROFILES_VARIABLE] = path
    return path
