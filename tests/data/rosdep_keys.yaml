# rosdep keys of package.xml, as rosdistro defines them (kept for tests/test_package_build.py).
#
# Source: https://github.com/ros/rosdistro, commit 8468e88ccd523427f9131e39d2af0938f1c298b2
# (2026-08-22), files rosdep/python.yaml and rosdep/base.yaml (keys) and jazzy/distribution.yaml
# (ROS packages, which rosdep resolves through the distribution, not through a key).
# Each key: the file that defines it and its debian / ubuntu rule (a pip key installs from PyPI).
# Update: read the same files of a newer rosdistro commit and replace the entries.
source:
  repository: ros/rosdistro
  commit: 8468e88ccd523427f9131e39d2af0938f1c298b2
  date: '2026-08-22'
keys:
  python3-numpy:
    file: rosdep/python.yaml
    debian: [python3-numpy]
    ubuntu: [python3-numpy]
  python3-scipy:
    file: rosdep/python.yaml
    debian: [python3-scipy]
    ubuntu: [python3-scipy]
  python3-yaml:
    file: rosdep/python.yaml
    debian: [python3-yaml]
    ubuntu: [python3-yaml]
  python3-matplotlib:
    file: rosdep/python.yaml
    debian: [python3-matplotlib]
    ubuntu: [python3-matplotlib]
  python3-pil:
    file: rosdep/python.yaml
    debian: [python3-pil]
    ubuntu: [python3-pil]
  python3-serial:
    file: rosdep/python.yaml
    debian: [python3-serial]
    ubuntu: [python3-serial]
  casadi-pip:
    file: rosdep/python.yaml
    debian: {pip: {packages: [casadi]}}
    ubuntu: {pip: {packages: [casadi]}}
  python3-filterpy-pip:
    file: rosdep/python.yaml
    debian: {pip: {packages: [filterpy]}}
    ubuntu: {pip: {packages: [filterpy]}}
  python3-pymavlink-pip:
    file: rosdep/python.yaml
    debian: {pip: {packages: [pymavlink]}}
    ubuntu: {pip: {packages: [pymavlink]}}
  mcap-ros2-support:
    file: rosdep/python.yaml
    debian: {pip: {packages: [mcap-ros2-support]}}
    ubuntu: {pip: {packages: [mcap-ros2-support]}}
  python3-pytest:
    file: rosdep/python.yaml
    debian: [python3-pytest]
    ubuntu: [python3-pytest]
  python3-hypothesis:
    file: rosdep/python.yaml
    debian: [python3-hypothesis]
    ubuntu: [python3-hypothesis]
  python3-rosbags-pip:
    file: rosdep/python.yaml
    debian: {pip: {packages: [rosbags]}}
    ubuntu: {pip: {packages: [rosbags]}}
#: ROS 2 Jazzy packages of package.xml (jazzy/distribution.yaml, release packages)
jazzy_packages:
  - ament_copyright
  - ament_flake8
  - ament_index_python
  - ament_pep257
  - builtin_interfaces
  - diagnostic_msgs
  - geometry_msgs
  - launch
  - launch_ros
  - lifecycle_msgs
  - nav_msgs
  - rcl_interfaces
  - rclpy
  - rosgraph_msgs
  - sensor_msgs
  - std_msgs
  - std_srvs
  - tf2_msgs
  - trajectory_msgs
