import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'quadmanip_sim'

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
    description='Plant simulator: integrator, actuators, sensors, wind, contact, scheduled events (core) and the 1 kHz plant node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'plant_node = quadmanip_sim.plant_node:main',
        ],
    },
)
