"""ROS 2 nodes of robust_traj_ros: thin adapters over :mod:`robust_traj_ros.core`."""
