"""ROS 2 glue of robust_traj_ros: topic names and QoS profiles (:mod:`.topics`) and
message <-> core-object conversions (:mod:`.conversions`).

Nothing here creates a node; the nodes live in :mod:`robust_traj_ros.nodes`.
The interface contract is ``docs/ros_interfaces.md``.
"""
