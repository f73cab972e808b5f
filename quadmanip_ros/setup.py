import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'quadmanip_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='quadmanip maintainers',
    maintainer_email='maintainers@quadmanip.dev',
    description='ROS 2 adapter toolkit shared by the quadmanip nodes: topic names and QoS, declarative parameters from the one parameter file, lockstep tick buffers, executor and signal handling, diagnostics.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            
        ],
    },
)
