"""ament_python package `kinect_slam`: the library plus its ROS 2 nodes.

Installs the ament index marker and package.xml under share/ so `ros2 run kinect_slam <node>`
finds the console scripts that setup.cfg puts in lib/kinect_slam; the launch files, parameters
and RViz configuration under share/kinect_slam; for colcon also bin/kinect-slam, which a sourced
workspace has on PATH (pip makes its own console scripts). Builds the native helpers
(kinect_slam/mapping/_octree_native.cpp and _cloud_native.cpp,
kinect_slam/frontend/_gicp_native.cpp, _refine_native.cpp, _ransac_native.cpp and
_match_native.cpp, kinect_slam/io/_png_native.cpp, loaded with ctypes) when a C++ compiler is
there; without them the package still installs, the octree uses pyoctomap's own insertion, the
map cloud numpy, GICP open3d's, the reprojection refinement and RANSAC's scoring numpy, the
matching OpenCV's brute force and the PNG decoding OpenCV's (as it does where libdeflate.so.0 is
missing).
"""
import sys
from glob import glob

from setuptools import Extension, find_packages, setup

PACKAGE = 'kinect_slam'
WHEEL = any(command in sys.argv for command in ('bdist_wheel', 'editable_wheel'))

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['kinect_slam', 'kinect_slam.*', 'kinect_slam_ros',
                                    'kinect_slam_ros.*']),
    package_data={'kinect_slam_ros': ['fastdds_large_data.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml', 'LICENSE']),
        (f'share/{PACKAGE}/launch', sorted(glob('launch/*.launch.py'))),
        (f'share/{PACKAGE}/config', ['config/kinect_slam.yaml',
                                     'kinect_slam_ros/fastdds_large_data.xml']),
        (f'share/{PACKAGE}/rviz', ['rviz/kinect_slam.rviz']),
    ] + ([] if WHEEL else [('bin', ['scripts/kinect-slam'])]),
    ext_modules=[Extension('kinect_slam.mapping._octree_native',
                           ['kinect_slam/mapping/_octree_native.cpp'],
                           language='c++', optional=True,
                           extra_compile_args=['-O2', '-std=c++14', '-ffp-contract=off']),
                 Extension('kinect_slam.mapping._cloud_native',
                           ['kinect_slam/mapping/_cloud_native.cpp'],
                           language='c++', optional=True,
                           extra_compile_args=['-O2', '-std=c++14', '-ffp-contract=off']),
                 Extension('kinect_slam.frontend._gicp_native',
                           ['kinect_slam/frontend/_gicp_native.cpp'],
                           depends=['kinect_slam/frontend/_solve6.h'],
                           language='c++', optional=True,
                           extra_compile_args=['-O3', '-std=c++14']),
                 Extension('kinect_slam.frontend._refine_native',
                           ['kinect_slam/frontend/_refine_native.cpp'],
                           depends=['kinect_slam/frontend/_solve6.h'],
                           language='c++', optional=True,
                           extra_compile_args=['-O3', '-std=c++14']),
                 Extension('kinect_slam.frontend._ransac_native',
                           ['kinect_slam/frontend/_ransac_native.cpp'],
                           language='c++', optional=True,
                           extra_compile_args=['-O3', '-std=c++14']),
                 Extension('kinect_slam.frontend._match_native',
                           ['kinect_slam/frontend/_match_native.cpp'],
                           language='c++', optional=True,
                           extra_compile_args=['-O3', '-std=c++14']),
                 Extension('kinect_slam.io._png_native', ['kinect_slam/io/_png_native.cpp'],
                           language='c++', optional=True, libraries=['dl'],
                           extra_compile_args=['-O3', '-std=c++14'])],
    python_requires='>=3.10',
    install_requires=[
        'numpy',
        'scipy',
        'opencv-contrib-python-headless',
        'open3d',
        'gtsam',
        'pyoctomap',
        'rosbags',
        'pyyaml',
        'matplotlib',
        'tqdm',
    ],
    extras_require={
        # On a real ROS 2 install these come from the distribution (package.xml exec_depends).
        'ros': [
            'ros-jazzy-rclpy[fastrtps]',
            'ros-jazzy-std-msgs',
            'ros-jazzy-std-srvs',
            'ros-jazzy-sensor-msgs',
            'ros-jazzy-geometry-msgs',
            'ros-jazzy-nav-msgs',
            'ros-jazzy-visualization-msgs',
            'ros-jazzy-diagnostic-msgs',
            'ros-jazzy-rosgraph-msgs',
            'ros-jazzy-ament-index-python',  # how `ros2 run` finds lib/kinect_slam/<node>
        ],
        'test': ['pytest', 'evo', 'hypothesis'],
        # `kinect-slam batch`: many sequences x configurations on a Dask cluster
        'batch': ['distributed'],
        'viewer': ['rerun-sdk'],  # kinect-slam run --viewer rerun
    },
    zip_safe=False,
    maintainer='kinect_slam developers',
    maintainer_email='dev@kinect-slam.invalid',
    description='RGB-D SLAM for Kinect-class cameras with ROS 2 nodes',
    license='BSD-3-Clause',
    entry_points={
        'console_scripts': [
            'kinect-slam = kinect_slam.__main__:program',
            'rgbd_odometry = kinect_slam_ros.entry:rgbd_odometry',
            'rgbd_slam = kinect_slam_ros.entry:rgbd_slam',
            'rgbd_player = kinect_slam_ros.entry:rgbd_player',
        ],
    },
)
