from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'conveyor_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'benchmarks']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*')),
        # conveyorctl scope's page and uPlot (with its LICENCE), for an installed (colcon) copy
        ('share/' + PACKAGE + '/static', glob('conveyor_ros/conveyorctl/static/*.*')),
        ('share/' + PACKAGE + '/static/uplot', glob('conveyor_ros/conveyorctl/static/uplot/*')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='conveyor_ros maintainers',
    maintainer_email='maintainers@conveyor-ros.org',
    description='Servo-driven conveyor plant: real-time simulator and SocketCAN driver on one '
                'ROS 2 interface',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'model = conveyor_ros.cli.main:main',
            'conveyor-model = conveyor_ros.cli.main:main',
            'simulator = conveyor_ros.nodes.simulator:main',
            'pid_controller = conveyor_ros.nodes.pid_controller:main',
            'state_feedback_controller = conveyor_ros.nodes.state_feedback_controller:main',
            'drive_emulator = conveyor_ros.drive.emulator_cli:main',
            'driver = conveyor_ros.nodes.driver:main',
            'play = conveyor_ros.nodes.play:main',
            'conveyorctl = conveyor_ros.conveyorctl.cli:main',
        ],
    },
)
