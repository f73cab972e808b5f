import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'quadmanip_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'), glob('config/*.yaml')),
        (os.path.join('share', package_name, 'scenarios'), glob('scenarios/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='quadmanip maintainers',
    maintainer_email='maintainers@quadmanip.dev',
    description='Scenarios, the quadmanip command, ROS-graph and in-process runners, recorder, reports and replay.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'recorder_node = quadmanip_bringup.recorder_node:main',
            'quadmanip = quadmanip_bringup.cli:main',
        ],
    },
)
