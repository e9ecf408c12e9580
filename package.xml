<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>robust_traj_ros</name>
  <version>0.1.0</version>
  <description>Robust trajectory planning and tracking for UAVs, packaged for ROS 2 Jazzy.</description>
  <maintainer email="dev@robust-traj.local">robust_traj_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key resolves with rosdep on Jazzy: ROS packages through jazzy/distribution.yaml,
       the others through rosdistro's rosdep/python.yaml (the *-pip keys install from PyPI,
       where Debian/Ubuntu have no package). tests/data/rosdep_keys.yaml keeps the rosdistro
       entries; tests/test_package_build.py checks every key against it. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- the figures' PNG writer (core/atomic.py) imports PIL itself -->
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>casadi-pip</exec_depend>
  <exec_depend>python3-filterpy-pip</exec_depend>
  <exec_depend>python3-pymavlink-pip</exec_depend>
  <!-- pymavlink opens a serial link (a companion computer's TELEM port) with pyserial,
       which it does not require itself -->
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- jsbsim (the JSBSim vehicle: sim_uav vehicle:=jsbsim, robust-traj jsbsim) has no rosdep
       key in rosdistro: pip install jsbsim (setup.py's install_requires has it); nor have
       dask, distributed and pyarrow (robust-traj campaign): pip install '.[campaign]' -->

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
