"""Setup for the robust_traj_ros ament_python package.

ENTRY_POINTS is the single source of truth for console scripts; tests parse
it with ``ast`` to know which executables colcon must install under
``lib/robust_traj_ros``. Keep it a plain list of string literals.
"""
import re
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE_NAME = 'robust_traj_ros'
# the one version source: robust_traj_ros/version.py (a test checks package.xml)
VERSION = re.search(r'__version__ = "([^"]+)"',
                    Path(__file__).with_name(PACKAGE_NAME).joinpath('version.py').read_text()).group(1)

ENTRY_POINTS = [
    'robust-traj = robust_traj_ros.apps.cli:main',
    'planner_node = robust_traj_ros.nodes.planner:main',
    'drag_estimator_node = robust_traj_ros.nodes.drag_estimator:main',
    'controller_node = robust_traj_ros.nodes.controller:main',
    'sim_uav_node = robust_traj_ros.nodes.sim_uav:main',
    'mavlink_bridge_node = robust_traj_ros.nodes.mavlink_bridge:main',
]

setup(
    name=PACKAGE_NAME,
    version=VERSION,
    packages=find_packages(exclude=['tests', 'tests.*']),
    # the package's own JSBSim aircraft (found at run time next to robust_traj_ros/jsbsim)
    package_data={'robust_traj_ros.jsbsim': ['aircraft/*/*.xml', 'aircraft/*/Engines/*.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE_NAME]),
        ('share/' + PACKAGE_NAME, ['package.xml']),
        ('share/' + PACKAGE_NAME + '/config', sorted(glob('config/*.yaml'))),
        ('share/' + PACKAGE_NAME + '/config/campaigns', sorted(glob('config/campaigns/*.yaml'))),
        ('share/' + PACKAGE_NAME + '/config/params', sorted(glob('config/params/*.yaml'))),
        ('share/' + PACKAGE_NAME + '/launch', sorted(glob('launch/*.py'))),
    ],
    install_requires=[
        'numpy',
        'scipy',
        'casadi>=3.6',
        'pyyaml',
        'matplotlib',
        'pillow',
        'filterpy',
        'jsbsim',
    ],
    extras_require={
        'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces',
                'mcap', 'mcap-ros2-support'],
        'mavlink': ['pymavlink>=2.4.40', 'pyserial'],
        'campaign': ['dask[distributed]', 'pyarrow', 'tqdm'],
        'bench': ['rockit-meco'],
        'campaign-slurm': ['dask[distributed]', 'pyarrow', 'tqdm', 'dask-jobqueue'],
        'test': ['pytest', 'pytest-xdist', 'hypothesis', 'colcon-common-extensions',
                 'pytest-timeout', 'pymavlink>=2.4.40', 'mavsdk>=4.1,<5', 'pyserial',
                 'rosbags>=0.10', 'dask[distributed]', 'pyarrow', 'tqdm', 'ruff>=0.12,<0.18'],
    },
    python_requires='>=3.10',
    zip_safe=True,
    maintainer='robust_traj_ros developers',
    maintainer_email='dev@robust-traj.local',
    description='Robust trajectory planning and tracking for UAVs (ROS 2 Jazzy).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': ENTRY_POINTS,
    },
)
