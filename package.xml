<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quanser_im</name>
  <version>0.1.0</version>
  <description>
    Reinforcement learning with intrinsic motivation on the Quanser cart-pole.
    One ament_python distribution that installs the ROS packages cartpole_sim,
    rl_agent, intrinsic_reward and hw_bridge.
  </description>
  <maintainer email="founders@quanser-im.invalid">quanser-im founders</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
