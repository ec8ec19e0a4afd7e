"""ament_python build of selfcal_ros. Dependencies live in requirements.txt (pip) and package.xml (rosdep)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "selfcal_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    package_data={PACKAGE: ["assets/*", "assets/**/*"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch_configs", glob("launch_configs/*")),
    ],
    zip_safe=False,
    maintainer="selfcal_ros maintainers",
    description="Online self-supervised camera intrinsics recalibration for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "recalibrator = selfcal_ros.node:main",
            "selfcal = selfcal_ros.cli:main",
        ],
    },
)
