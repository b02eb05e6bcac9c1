"""Private ROS domains: a ROS_DOMAIN_ID no other run on this machine holds (no plant
knowledge). Tests, benchmarks and the launchers share one lock scheme, a flock on
``$TMPDIR/quanser_im_ros_domains/<id>.lock`` held for the run's life, so they never meet;
a process that dies releases its domain."""
import fcntl
import tempfile
from pathlib import Path

from cartpole_sim.ros_common.environment import this_machine_only

LOCK_DIR = Path(tempfile.gettempdir()) / "quanser_im_ros_domains"
LAUNCH_DOMAINS = range(150, 200)     # the launchers' own ROS domains (tests use 1..101)


def acquire_domain(candidates, who="another run"):
    """(domain, lock handle) of the first of ``candidates`` no other process holds; keep
    the handle open as long as the domain is used. RuntimeError when all are taken."""
    LOCK_DIR.mkdir(exist_ok=True)
    candidates = list(candidates)
    for domain in candidates:
        handle = open(LOCK_DIR / f"{domain}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return domain, handle
    raise RuntimeError(f"all ROS domains {candidates[0]}..{candidates[-1]} are in use by {who}")


def isolate(env, program):
    """Put ``env`` (a launcher's children's environment) on a ROS domain of its own,
    reached over loopback only, and say so; returns the lock handle to keep open.
    RuntimeError when every launcher domain is taken."""
    domain, handle = acquire_domain(LAUNCH_DOMAINS, "other launchers")
    env.update(this_machine_only(domain))
    print(f"{program}: isolated on ROS_DOMAIN_ID={domain} (look at it from outside with "
          f"that domain, e.g. ROS_DOMAIN_ID={domain} ros2 topic list)", flush=True)
    return handle
