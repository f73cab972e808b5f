import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'quadmanip_estimation'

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
    description='FTRLS contact-force and environment-impedance estimator (core) and its node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'ftrls_node = quadmanip_estimation.ftrls_node:main',
        ],
    },
)
