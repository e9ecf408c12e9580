"""Shared pytest set-up for robust_traj_ros.

Environment defaults are set at import time, before any test module can
import rclpy or matplotlib:

* ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST keeps DDS discovery on this host.
* ROS_DOMAIN_ID: a domain id that this pytest process holds for the session
  (robust_traj_ros.ros.isolation.DomainLock, a lock file per id), so concurrent test runs
  and flights on one machine never share a domain (ROS subprocesses get their own:
  tests/ros_harness.py).
* MPLBACKEND=Agg: no display is needed.
"""
import os

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('MPLBACKEND', 'Agg')

from robust_traj_ros.ros.isolation import DomainLock  # noqa: E402 (no rclpy: a lock file)

_DOMAIN = DomainLock()          # held until the process ends
os.environ['ROS_DOMAIN_ID'] = str(_DOMAIN.domain)


def pytest_configure(config):
    config.addinivalue_line('markers', 'slow: long-running test (colcon build, full benchmarks)')
    config.addinivalue_line('markers', 'ros: test that starts rclpy / ROS 2 nodes')
    config.addinivalue_line('markers', 'realtime: test whose loop runs on the wall clock; '
                            './run-tests runs these after the others, one at a time')


# ---------------------------------------------------------------- core fixtures
import pytest  # noqa: E402

REPO_CONFIG = os.path.join(os.path.dirname(__file__), '..', 'config')


@pytest.fixture(scope='session')
def problem():
    """The shipped problem (config/uav_climb.yaml)."""
    from robust_traj_ros.core.problem import load_problem
    return load_problem(os.path.join(REPO_CONFIG, 'uav_climb.yaml'))


@pytest.fixture(scope='session')
def plans(problem):
    """Cases 0-3 of the shipped problem, solved once per test session."""
    from robust_traj_ros.apps.compare import solve_all
    return solve_all(problem, progress=lambda msg: None)
