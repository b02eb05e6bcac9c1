"""``ros2 run rl_agent recover IN OUT``: rewrite a cut-off bag into a complete one.

A recorder killed by SIGKILL or a power loss leaves a bag without its summary; standard
readers refuse it. This keeps every message of its complete chunks (a recorder puts a
chunk on disk at least twice a second, so all but the last moments), with its schemas,
channels and metadata records, and writes them as a complete bag (what `mcap recover`
and rosbag2's reindex do). A complete bag is copied. OUT must not exist. No ROS needed.
"""
import sys

from cartpole_sim.ros_common.process import fail
from rl_agent.recording.format import BagError
from rl_agent.recording.salvage import recover

USAGE = "usage: ros2 run rl_agent recover IN.mcap OUT.mcap"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(USAGE + "\n\n" + __doc__.split("\n\n", 1)[1].strip())
        return 0
    if len(argv) != 2:
        return fail("recover", f"expected 2 arguments IN OUT, got {len(argv)} ({USAGE})")
    source, destination = argv
    try:
        report = recover(source, destination)
    except BagError as error:        # a missing, foreign or unreadable source, OUT taken
        return fail("recover", str(error), 2)
    except OSError as error:
        return fail("recover", f"{error.filename or destination}: {error.strerror}", 1)
    print(f"recover: {source}: {report}; wrote {destination}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
