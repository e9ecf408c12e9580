"""ROS 2 glue of robust_traj_ros: topic names and QoS profiles (:mod:`.topics`), message <->
core-object conversions (:mod:`.conversions`), the nodes' parameter tables and their one
declaration helper and params files (:mod:`.params`), the lockstep executor
(:mod:`.lockstep`), the flight monitor (:mod:`.monitor`), the MCAP recorder
(:mod:`.recording`), the isolation of runs (:mod:`.isolation`: a ROS domain per run,
directory locks) and the nodes' log throttle per kind of event (:mod:`.throttle`).

The nodes live in :mod:`robust_traj_ros.nodes`. The interface contract is
``docs/ros_interfaces.md``.
"""
