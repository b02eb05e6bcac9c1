"""Waiting for something over ROS with a deadline (no plant knowledge)."""
import time

SPIN_PERIOD_SEC = 0.05     # how long one spin_once may block while waiting


def spin_while_waiting(executor, done, timeout):
    """Spin ``executor`` until ``done()`` is true (returns True) or ``timeout`` seconds
    have passed (returns False)."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=SPIN_PERIOD_SEC)
    return True


def spin_until(executor, done, timeout, timed_out):
    """Spin ``executor`` until ``done()`` is true. After ``timeout`` seconds raise
    ``timed_out()``: an exception built at that moment, so its message can say what was
    still missing."""
    if not spin_while_waiting(executor, done, timeout):
        raise timed_out()


def spin_for(executor, seconds):
    """Spin ``executor`` for ``seconds`` (callbacks keep running meanwhile)."""
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        executor.spin_once(timeout_sec=min(SPIN_PERIOD_SEC, left))
