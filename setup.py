"""Packaging for lepex_ros (ament_python conventions, also installable with pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = 'lepex_ros'

# Executables, installed into lib/lepex_ros so `ros2 run lepex_ros <name>` works.
# Add new ones here as "name = module:function".
CONSOLE_SCRIPTS = [
    'lepex = lepex_ros.app.cli:main',
    'hydraulic_driver = lepex_ros.nodes.hydraulic_driver:main',
    'rbf_observer = lepex_ros.nodes.rbf_observer:main',
    'force_controller = lepex_ros.nodes.force_controller:main',
    'force_reference = lepex_ros.nodes.force_reference:main',
    'bag_recorder = lepex_ros.nodes.bag_recorder:main',
    'lepex_stack = lepex_ros.nodes.composed:main',
    'foxglove_bridge = lepex_ros.nodes.foxglove_bridge:main',
    'lepex_loop = lepex_ros.ros.loop_manager:main',
]

INSTALL_REQUIRES = [
    'numpy>=1.24',
    'scipy>=1.10',
    'matplotlib>=3.6',
    'PyYAML>=6.0',
    'mcap>=1.1',
    'rosbags>=0.10',
    'tqdm>=4.60',
    'distributed>=2024.1',
    'foxglove-sdk>=0.30,<0.31',
    'websockets>=15',
]

setup(
    name=PACKAGE_NAME,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE_NAME]),
        ('share/' + PACKAGE_NAME, ['package.xml']),
        ('share/' + PACKAGE_NAME + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + PACKAGE_NAME + '/launch', glob('launch/*.py')),
    ],
    # what the package imports (ranges; requirements.txt pins the tested versions, and
    # test/test_packaging.py checks the two agree). ROS 2 itself (rclpy, message packages) is not
    # listed: it comes from the ROS install (package.xml) or the ros-jazzy-* wheels.
    install_requires=INSTALL_REQUIRES,
    zip_safe=True,
    maintainer='lepex team',
    maintainer_email='lepex@example.com',
    description='Force-tracking controller for a hydraulic exoskeleton ankle (ROS 2 Jazzy)',
    license='Apache-2.0',
    entry_points={
        'console_scripts': CONSOLE_SCRIPTS,
    },
)
