"""Recording: the bag format (``format``, ``definitions``, ``writer``, ``reader``,
``salvage``; no rclpy), the run's records in a bag (``run_metadata``), the topic selection
of the nodes (``topics``), the record and replay nodes and ``recover``."""
