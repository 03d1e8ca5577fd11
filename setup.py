from glob import glob

from setuptools import find_packages, setup

package_name = 'fidel_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='fidel_ros maintainers',
    maintainer_email='fidel@example.com',
    description='FIDeL failure monitor for imitation-learning robots (ROS 2 Jazzy).',
    license='Apache-2.0',
    # fidel_ros.sim's Meta-World scenes and `replay --ray` (requirements/sim.txt and
    # requirements/ray.txt have the tested pins)
    extras_require={'test': ['pytest'],
                    'sim': ['metaworld==3.1.1', 'mujoco==3.3.0', 'gymnasium==1.4.0'],
                    'ray': ['ray[client]==2.60.0']},
    entry_points={
        'console_scripts': [
            'monitor = fidel_ros.ros.monitor:main',
            'stop_bridge = fidel_ros.ros.stop_bridge:main',
            'play = fidel_ros.ros.play:main',
            'fidel = fidel_ros.tools.cli:main',
        ],
    },
)
