"""robust_traj_ros: robust trajectory optimization with closed-loop sensitivities.

Architecture:

* :mod:`robust_traj_ros.core` -- the algorithm, free of ROS: models, the
  sensitivity-augmented OCP, plans, simulation and control laws, validation,
  the drag estimator.
* :mod:`robust_traj_ros.cli` -- the ``robust-traj`` command line.
* ROS 2 nodes (thin adapters around the core) live beside them.
"""

__version__ = "0.1.0"
