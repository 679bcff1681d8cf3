"""ament_python package kls_fusion; also a plain ``pip install .`` with no ROS installed."""
from glob import glob

from setuptools import find_packages, setup

package_name = "kls_fusion"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["kls_fusion", "kls_fusion.*", "msg_adapters", "msg_adapters.*"]),
    package_data={"kls_fusion": ["data/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.26",
        "scipy>=1.11",
        "pyyaml>=6",
        "rosbags>=0.10",
        "open3d>=0.18",
        "laspy[lazrs]>=2.5",
        "pyproj>=3.6",
        "gtsam>=4.2",
        "matplotlib>=3.8",
        "cvxopt>=1.3",  # CHOLMOD sparse Cholesky for the batch adjustment (wheel bundles SuiteSparse)
    ],
    extras_require={
        "dds": ["cyclonedds>=11.0.1,<11.1"],
        "copc": ["copclib>=2.6"],  # kls-fusion export --format copc
        "campaign": ["dask[distributed]>=2026.11"],  # kls-fusion campaign
        "test": ["pytest>=7", "pytest-xdist>=3", "hypothesis>=6", "cyclonedds>=11.0.1,<11.1", "ruff>=0.6", "mypy>=1.10", "copclib>=2.6",
                 "dask[distributed]>=2026.11"],
    },
    zip_safe=True,
    maintainer="kls_fusion developers",
    maintainer_email="kls-fusion@example.org",
    description="Holistic GNSS/IMU/LiDAR adjustment for kinematic laser scanning",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "kls-fusion = kls_fusion.cli:main",
            "fusion_node = kls_fusion.nodes.fusion_node:main",
            "recorder_node = kls_fusion.nodes.recorder_node:main",
        ],
    },
)
