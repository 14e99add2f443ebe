"""ament_python build of insar_metrology (works with `pip install .` and with colcon)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'insar_metrology'
NODES = ['mast_dynamics', 'camera', 'laser_rangefinder', 'estimator', 'recorder', 'visualizer', 'star_sensor',
         'baseline_combiner']

setup(
    name=PACKAGE,
    version='0.1.0',
    package_dir={'': 'src'},
    packages=find_packages('src'),
    package_data={PACKAGE: ['py.typed']},   # PEP 561: the package ships its annotations
    python_requires='>=3.10',
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', sorted(glob('config/*.yaml'))),
        (f'share/{PACKAGE}/msgs_spec', sorted(glob('msgs_spec/*'))),
        # `ros2 run insar_metrology <node>` looks in <prefix>/lib/<package>/; pip keeps the
        # executable bit of these small launchers (see scripts/ros2_entry/README).
        (f'lib/{PACKAGE}', sorted(p for p in glob('scripts/ros2_entry/*') if '.' not in p[-4:])),
    ],
    install_requires=[
        'numpy>=1.26,<3',
        'scipy>=1.11,<2',
        'PyYAML>=6,<7',
        'matplotlib>=3.8,<4',  # plots (simulate --plots, budget, analyze); imported lazily, Agg
        # rosbag2 recording and reading; the recorder's flush uses rosbags internals: keep it tight
        'rosbags>=0.11.9,<0.12',
        'mcap>=1.6,<2',        # stream reader for salvaging an unclosed MCAP segment
    ],
    extras_require={
        'ros': [
            'ros-jazzy-rclpy[fastrtps]>=7.1,<8',
            'ros-jazzy-common-interfaces>=5.3,<6',
        ],
        'test': [
            'pytest>=8,<10',
            # executing examples/quickstart.ipynb in tests/test_notebook.py (imported there only)
            'nbclient>=0.10,<0.12',
            'nbformat>=5.9,<6',
            'ipykernel>=6.29,<8',
            # the live view's tests (tests/view/fgws.py): a WebSocket client speaking Foxglove's
            # protocol, and the protobuf runtime that decodes the SDK's messages by their schema
            'websockets>=13,<18',
            'protobuf>=5,<8',
        ],
        # the live Foxglove view (visualizer node, run/replay --view); imported only by
        # insar_metrology.view.server. A compiled wheel with no dependencies; 0.x: minor bumps break
        'view': ['foxglove-sdk>=0.30,<0.31'],
        # `colcon build` from the venv (README "In a ROS 2 workspace"; tests/nodes/test_colcon.py)
        'colcon': [
            'colcon-core>=0.21,<0.22',          # the `colcon` command, the Python build task
            'colcon-ros>=0.5,<0.6',             # package.xml, build_type ament_python
            'colcon-python-setup-py>=0.2.9,<0.3',  # reads setup.py's metadata
            'colcon-bash>=0.5,<0.6',            # install/setup.bash
            # `setup.py develop --editable` (--symlink-install) is gone in setuptools 80: with it
            # colcon silently copies instead of linking
            'setuptools>=64,<80',
        ],
        # `bench filter`: the comparison with filterpy's KalmanFilter (benchmark only)
        'bench': ['filterpy>=1.4.5,<2'],
        # `campaign run/rerun` (Monte Carlo campaigns on Dask, Parquet archive); imported only by
        # insar_metrology.campaign, the core works without them
        'campaign': ['dask[distributed]>=2024.8,<2027', 'pyarrow>=15,<27'],
    },
    entry_points={
        'console_scripts': [
            'insar-metrology = insar_metrology.cli:main',
        ] + [f'{n} = insar_metrology.nodes.{n}:main' for n in NODES],
    },
    zip_safe=True,
)
