"""ament_python package: colcon installs the executables into lib/tie_ros/ (where
`ros2 run` looks) and config, sample bags and checkpoints into share/tie_ros/."""
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "tie_ros"
HERE = Path(__file__).resolve().parent

# name -> module with a main(); every one is also an `ros2 run tie_ros NAME` executable.
EXECUTABLES = {
    "record_scenes": "tie_ros.data.record",
    "bag2data": "tie_ros.data.bag2data",
    "predictor": "tie_ros.ros.node",
    "train": "tie_ros.tools.train",
    "evaluate": "tie_ros.tools.evaluate",
    "benchmark": "tie_ros.tools.benchmark",
}


def share_tree(folder: str, target: str | None = None):
    """data_files entries that mirror `folder` under share/tie_ros/`target` (default: same name)."""
    entries = {}
    for path in sorted((HERE / folder).rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts:
            rel = path.relative_to(HERE / folder)
            dest = Path("share", PACKAGE, target or folder, rel.parent)
            entries.setdefault(str(dest), []).append(str(path.relative_to(HERE)))
    return list(entries.items())


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        *share_tree("config"),
        *share_tree("bags"),
        *share_tree("tie_ros/checkpoints", "checkpoints"),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="tie_ros maintainers",
    maintainer_email="tie-ros-maintainers@example.com",
    description="Learned particle digital twin (TIE+) for ROS 2",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": [f"{name} = {module}:main" for name, module in EXECUTABLES.items()]},
)
