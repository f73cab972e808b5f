import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'quadmanip_control'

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
    description='DOb inner loops, attitude loop, allocation, task-space impedance law and reference trajectories (cores) with their nodes.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'impedance_node = quadmanip_control.impedance_node:main',
            'dob_node = quadmanip_control.dob_node:main',
            'reference_node = quadmanip_control.reference_node:main',
        ],
    },
)
