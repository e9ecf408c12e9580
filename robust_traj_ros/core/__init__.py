"""The ROS-free algorithmic core (model, OCP, plan, simulation, estimator)."""
