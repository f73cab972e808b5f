import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'quadmanip_model'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'), glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='quadmanip maintainers',
    maintainer_email='maintainers@quadmanip.dev',
    description='The quadrotor-manipulator as math: parameters, kinematics, Jacobians, Pinocchio dynamics, input map, wind and contact models, FTRLS regressor. No rclpy.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
        ],
    },
)
