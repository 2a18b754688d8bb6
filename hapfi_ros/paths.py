"""The package's shipped files (``models/``, ``bags/``, ``config/``, ``launch/``), found by path or by name.

One rule everywhere (planner parameters, ``hapfi`` options, the players' ``--episode``): a spec that names an
existing path is that path; otherwise it is a shipped name, with or without its folder (``hapfi-full`` or
``models/hapfi-full``; ``bags/<episode>``, a bare ``<episode>``, or ``bags/`` for them all), looked up in the
package's share folders: a sourced colcon workspace's, the install prefix's (colcon or pip, sourced or
not), the venv's, the source tree.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "hapfi_ros"
#: The folder above the package: the source tree, or ``<prefix>/lib/pythonX.Y/site-packages`` when installed.
PACKAGE_ROOT = Path(__file__).resolve().parents[1]
#: The planner's default checkpoint, under models/.
DEFAULT_MODEL = "hapfi-full"
#: Names shown in a not-found error before "and N more".
LISTED_NAMES = 12


def share_candidates() -> list[Path]:
    """Share folders to search, in order, each once."""
    candidates: list[Path] = []
    if os.environ.get("AMENT_PREFIX_PATH"):
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            candidates.append(Path(get_package_share_directory(PACKAGE)).resolve())
        except PackageNotFoundError:
            pass
    if PACKAGE_ROOT.name == "site-packages":
        candidates.append(PACKAGE_ROOT.parents[2] / "share" / PACKAGE)
    candidates.append(Path(sys.prefix).resolve() / "share" / PACKAGE)
    if PACKAGE_ROOT.name != "site-packages":
        candidates.append(PACKAGE_ROOT)
    return list(dict.fromkeys(candidates))


def shipped_name(kind: str, spec: str) -> str:
    """The name under ``<kind>/`` that ``spec`` gives: ``bags/x`` and ``x`` give ``x``; ``bags``, ``bags/``
    and '' give '' (the folder itself)."""
    spec = spec.strip().rstrip("/")
    return "" if spec == kind else spec.removeprefix(f"{kind}/")


def find_shipped_path(kind: str, spec: str = "") -> Path:
    """``spec`` where it names an existing path, else the shipped ``<kind>/<name>`` of the first share folder
    that has it (the whole ``<kind>`` folder for '' or ``<kind>/``). The error lists what is shipped."""
    if spec.strip() and Path(spec).expanduser().exists():
        return Path(spec).expanduser()
    name = shipped_name(kind, spec)
    folders = [root / kind for root in share_candidates() if (root / kind).is_dir()]
    if not Path(name).is_absolute():
        for folder in folders:
            if (folder / name).exists():
                return folder / name
    if not folders:
        raise FileNotFoundError(f"{spec!r} is no path, and no shipped {kind}/ folder was found (looked in "
                                + ", ".join(map(str, share_candidates())) + ")")
    entries = [entry for entry in folders[0].iterdir() if not entry.name.startswith(".")]
    names = sorted(entry.name for entry in [entry for entry in entries if entry.is_dir()] or entries
                   if entry.name != "README.md")
    listed = ", ".join(names[:LISTED_NAMES]) + (f" and {len(names) - LISTED_NAMES} more"
                                                if len(names) > LISTED_NAMES else "")
    raise FileNotFoundError(f"{spec!r} is neither a path nor a shipped name under {kind}/; shipped in "
                            f"{folders[0]}: {listed or 'nothing'}")


def find_shipped_model(spec: str = "") -> Path:
    """A checkpoint folder by path or by shipped name (``hapfi-full``, ``models/hapfi-full``); '' is the
    shipped default, :data:`DEFAULT_MODEL`."""
    return find_shipped_path("models", spec if spec.strip() else DEFAULT_MODEL)
