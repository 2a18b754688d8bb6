"""ament_python package set-up: installs the entry points and the share/ files ROS expects."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "hapfi_ros"
HERE = Path(__file__).parent


def share_tree(folder: str) -> list[tuple[str, list[str]]]:
    """(install dir, files) pairs that install ``folder`` under ``share/hapfi_ros`` as it is."""
    entries: dict[str, list[str]] = {}
    for path in sorted((HERE / folder).rglob("*")):
        if path.is_file() and not path.name.startswith("."):
            relative = path.relative_to(HERE)
            entries.setdefault(str(Path("share") / PACKAGE / relative.parent), []).append(str(relative))
    return sorted(entries.items())


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        *share_tree("config"),
        *share_tree("launch"),
        *share_tree("models"),
        *share_tree("bags"),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="hapfi_ros developers",
    maintainer_email="hapfi-ros@example.org",
    description="HAPFI next-sub-goal planner on ROS 2 topics, with ALFRED replay, training and scoring.",
    license="MIT",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "hapfi = hapfi_ros.cli:main",
            "planner = hapfi_ros.nodes.planner:main",
            "alfred_player = hapfi_ros.nodes.alfred_player:main",
            "alfred_sim = hapfi_ros.nodes.alfred_sim:main",
        ],
    },
)
