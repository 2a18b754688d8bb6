"""Where the package's shipped files (models/) are: installed share dir or the source tree."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "hapfi_ros"
SOURCE_ROOT = Path(__file__).resolve().parents[1]
#: The planner's default checkpoint, under models/.
DEFAULT_MODEL = "hapfi-full"


def share_candidates() -> list[Path]:
    """Share folders to search, in order: the ament index (colcon), the venv's share/, the source tree."""
    candidates: list[Path] = []
    if os.environ.get("AMENT_PREFIX_PATH"):
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            candidates.append(Path(get_package_share_directory(PACKAGE)))
        except PackageNotFoundError:
            pass
    candidates.append(Path(sys.prefix) / "share" / PACKAGE)
    candidates.append(SOURCE_ROOT)
    return candidates


def find_shipped_model(name: str) -> Path:
    """The folder ``models/<name>`` of the first share folder that has it."""
    searched = [root / "models" / name for root in share_candidates()]
    for folder in searched:
        if folder.is_dir():
            return folder
    raise FileNotFoundError(f"shipped model {name!r} not found; looked in " + ", ".join(map(str, searched)))


def find_shipped_path(kind: str, name: str = "") -> Path:
    """``<kind>/<name>`` (e.g. ``bags/<episode>``, or the whole ``bags`` folder) of the first share folder
    that has it."""
    searched = [root / kind / name if name else root / kind for root in share_candidates()]
    for path in searched:
        if path.exists():
            return path
    raise FileNotFoundError(f"shipped {kind} {name!r} not found; looked in " + ", ".join(map(str, searched)))
