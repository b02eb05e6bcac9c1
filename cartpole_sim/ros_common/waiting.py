"""Waiting for something over ROS with a deadline (no plant knowledge)."""
import time

SPIN_PERIOD_SEC = 0.05     # how long one spin_once may block while waiting


def spin_until(executor, done, timeout, timed_out):
    """Spin ``executor`` until ``done()`` is true. After ``timeout`` seconds raise
    ``timed_out()``: an exception built at that moment, so its message can say what was
    still missing."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise timed_out()
        executor.spin_once(timeout_sec=SPIN_PERIOD_SEC)


def spin_for(executor, seconds):
    """Spin ``executor`` for ``seconds`` (callbacks keep running meanwhile)."""
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        executor.spin_once(timeout_sec=min(SPIN_PERIOD_SEC, left))
