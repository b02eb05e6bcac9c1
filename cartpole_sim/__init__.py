"""cartpole_sim: the plant. Quanser cart-pole physics, the thesis's tasks, the plant
contract, the simulator node, and the ROS plumbing every package shares (``ros_common``)."""
