"""The life of a *job* node: one that does a piece of work and exits (the controller, the
train and run nodes), as opposed to :func:`node_tools.run_node`'s spin-forever nodes.

:func:`run_job` initialises rclpy, creates the node, hands it with an executor to the
job, and always destroys the node and shuts rclpy down. User mistakes and plant failures
are one line on stderr, never a traceback: a :class:`node_tools.StartupError` (bad
parameter) exits 2, a :class:`JobError` (a plant stopped answering, a run directory that
is not this run's…) exits 1, SIGINT/SIGTERM exit 130/143 after the job's own clean-up.
"""
import signal
import sys

from cartpole_sim import node_tools


class JobError(RuntimeError):
    """A job cannot go on; its message is shown as one line."""


class Interrupted(BaseException):
    """Raised inside the job by SIGINT/SIGTERM (a BaseException, like KeyboardInterrupt)."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _raise_interrupted(signum, _frame):
    raise Interrupted(signum)


def run_job(job, program, node_name, args=None):
    """Run ``job(node, executor) -> exit code`` in a fresh node ``node_name``."""
    import rclpy
    from rclpy.utilities import remove_ros_args
    args = list(sys.argv if args is None else args)
    node = executor = None
    previous = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        node_tools._init_rclpy(args)
        extra = remove_ros_args(args)[1:]
        if extra:
            raise node_tools.StartupError(
                f"unexpected argument(s) {' '.join(extra)!r}; parameters go after "
                "--ros-args, e.g. --ros-args -p seed:=3")
        node = rclpy.create_node(node_name)
        executor = node_tools.make_executor()
        executor.add_node(node)
        return job(node, executor)
    except node_tools.StartupError as error:
        return node_tools.fail(program, str(error), 2)
    except JobError as error:
        return node_tools.fail(program, str(error), 1)
    except Interrupted as interrupted:
        print(f"{program}: interrupted", file=sys.stderr, flush=True)
        return 128 + interrupted.signum
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
