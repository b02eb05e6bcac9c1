"""Placeholder: issue 12 builds it."""
import sys


def main():
    print("hw_bridge bridge_node: not built yet (issue 12)", file=sys.stderr)
    return 2
