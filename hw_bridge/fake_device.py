"""Placeholder: issue 12 builds it."""
import sys


def main():
    print("hw_bridge fake_device: not built yet (issue 12)", file=sys.stderr)
    return 2
