"""Plumbing every quanser-im package uses and that knows no plant: parameters, process
life of nodes and jobs, launching and supervising processes, waiting with a deadline,
ROS names, the ament prefix and the venv's ``ros2`` command."""
