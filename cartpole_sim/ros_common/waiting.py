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
