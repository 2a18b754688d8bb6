"""Shared test fixtures: the project's own ALFRED fixtures and the real ALFRED data when present."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURE_ALFRED = REPO / "test" / "fixtures" / "alfred"
SHARED_ALFRED = REPO.parent / "shared" / "data" / "alfred"
TRAIN_TAR = SHARED_ALFRED / "alfred-json_2.1.0-train.tar.xz"
VALID_SEEN_TAR = SHARED_ALFRED / "alfred-json_2.1.0-valid_seen.tar.xz"
#: A room for the fixture floor plans with enough receptacles for wrong navigations.
ROOM = ["CounterTop", "Fridge", "SinkBasin", "Cabinet", "Microwave", "DiningTable", "Drawer", "Desk", "Dresser",
        "Shelf", "SideTable", "GarbageCan", "Apple", "Egg", "Bowl", "Fork", "Spoon"]


@pytest.fixture(scope="session")
def valid_seen_tar() -> Path:
    if not VALID_SEEN_TAR.exists():
        pytest.skip(f"real ALFRED data not found at {SHARED_ALFRED} (CI has it beside the checkout)")
    return VALID_SEEN_TAR


@pytest.fixture(scope="session")
def train_tar() -> Path:
    if not TRAIN_TAR.exists():
        pytest.skip(f"real ALFRED data not found at {SHARED_ALFRED} (CI has it beside the checkout)")
    return TRAIN_TAR


@pytest.fixture(scope="session")
def valid_seen_episodes(valid_seen_tar) -> list:
    """Every real valid_seen annotation (``location`` convention)."""
    from hapfi_ros.alfred.trajectories import load_episodes

    return load_episodes(valid_seen_tar, "valid_seen")


@pytest.fixture(scope="session")
def alfred_scenes(valid_seen_tar) -> dict[str, list[str]]:
    """The object types of every real ALFRED floor plan (``scene_objects.json`` of the shared data)."""
    from hapfi_ros.alfred.synth import load_scene_objects

    return load_scene_objects(valid_seen_tar.parent / "scene_objects.json")


@pytest.fixture(scope="session")
def fixture_episodes() -> list:
    """The project's ALFRED fixture episodes (train): 8 annotations of 7 trajectories."""
    from hapfi_ros.alfred.trajectories import load_episodes

    return load_episodes(FIXTURE_ALFRED, "train")


@pytest.fixture(scope="session")
def episodes_by_task(fixture_episodes) -> dict:
    """The fixture episodes, one per task type."""
    return {episode.task_type: episode for episode in fixture_episodes}


@pytest.fixture(scope="session")
def scenes(fixture_episodes) -> dict[str, list[str]]:
    """Every fixture floor plan (of all the fixture episodes) furnished as ``ROOM``."""
    return {episode.floor_plan: ROOM for episode in fixture_episodes}


@pytest.fixture(scope="session")
def ros_tools() -> Path:
    """``.ros-ws/setup.bash`` with the real ROS 2 tools, up to date (``make ros-tools``); skips without
    ``../shared/ros``. Run commands with it through ``test/ros_shell.py``."""
    from .ros_shell import ensure_ros_tools

    return ensure_ros_tools()
