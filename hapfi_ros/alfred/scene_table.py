"""The receptacles of each ALFRED floor plan and where objects were seen lying, read off the plans.

AI2-THOR object ids carry the object's starting position (``CounterTop|-01.20|+00.90|+00.30``, x y z), and
the plans of all trajectories of a floor plan name many of its receptacles: every ``objectId`` and
``receptacleObjectId`` of the low actions and every id and ``coordinateReceptacleObjectId`` of the
high-level actions (its coordinates are four times the position, in x, z, y order). Per floor plan the table
holds:
- ``receptacles``: ``[class, x, y, z]`` of every fixed receptacle (and standing lamp) named, one per instance
  (positions within ``SAME_INSTANCE_M`` of one of the same class are the same instance);
- ``objects``: ``[class, x, y, z]`` of objects named that ``scene.object_poses`` never lists (desk lamps; not
  sliced pieces, which slicing makes);
- ``pairs``: ``[class, x, y, z, receptacle index]``: an object's starting position and the fixed receptacle
  it was first picked up from (``coordinateReceptacleObjectId`` of its first PickupObject), once each.

Rebuilt from the two shared archives (or unpacked ``json_2.1.0`` folders) with
``python -m hapfi_ros.alfred.scene_table TRAIN VALID_SEEN [--out config/scene_table.json]``; the shipped table
is ``config/scene_table.json`` (``load_scene_table``).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterable, Sequence
from functools import lru_cache
from pathlib import Path

from hapfi_ros.alfred.trajectories import iter_raw_trajectories, object_type
from hapfi_ros.alfred.world import FIXTURES, SLICEABLE, STANDALONE, is_fixed_receptacle, sliced_name
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.paths import find_shipped_path
from hapfi_ros.vocab import CANONICAL_NAME

TABLE_NAME = "scene_table.json"
TABLE_VERSION = 1
SPLITS: tuple[str, ...] = ("train", "valid_seen")
#: Two ids of one class closer than this (metres) name the same instance (ids are rounded to 1 cm; a basin
#: is named at points 3 cm apart; no two receptacles of a class stand this close).
SAME_INSTANCE_M = 0.1

Position = tuple[float, float, float]


def id_position(object_id: str) -> Position:
    """The x, y, z of an AI2-THOR object id (``Class|x|y|z``, sliced pieces and basins too)."""
    parts = object_id.split("|")
    try:
        return float(parts[1]), float(parts[2]), float(parts[3])
    except (IndexError, ValueError):
        raise InvalidInput(f"not an AI2-THOR object id with a position: {object_id!r:.80}") from None


def coordinate_position(coordinates: Sequence[float]) -> Position:
    """A ``coordinateObjectId`` position: four times x, x, z, z, y, y -> x, y, z."""
    return coordinates[0] / 4, coordinates[4] / 4, coordinates[2] / 4


def canonical(name: str) -> str | None:
    return CANONICAL_NAME.get(name.lower())


def is_place(name: str) -> bool:
    """A class the table keeps as a receptacle instance: a fixed receptacle or a standing lamp."""
    return is_fixed_receptacle(name) or name in STANDALONE


class FloorPlanTable:
    """The instances of one floor plan being collected."""

    def __init__(self) -> None:
        self.receptacles: list[list] = []
        self.objects: list[list] = []
        self.pairs: list[list] = []

    @staticmethod
    def _index(rows: list[list], name: str, position: Position) -> int:
        for index, (other, *at) in enumerate(rows):
            if other == name and math.dist(at[:3], position) < SAME_INSTANCE_M:
                return index
        rows.append([name, *(round(value, 2) for value in position)])
        return len(rows) - 1

    def receptacle(self, name: str, position: Position) -> int:
        return self._index(self.receptacles, name, position)

    def add(self, traj: dict) -> None:
        """Every instance named by one trajectory's plan."""
        posed = {canonical(pose["objectName"].split("_")[0]) for pose in traj["scene"].get("object_poses", [])}
        named: list[tuple[str, Position]] = []
        for action in traj["plan"]["low_actions"]:
            api = action["api_action"]
            named += [(object_type(api[key]), id_position(api[key])) for key in ("objectId", "receptacleObjectId")
                      if isinstance(api.get(key), str) and api[key].count("|") >= 3]
        picked: set[str] = set()
        for high in traj["plan"]["high_pddl"]:
            planner = high["planner_action"]
            object_id = planner.get("objectId")
            if isinstance(object_id, str) and object_id.count("|") >= 3:
                named.append((object_type(object_id), id_position(object_id)))
            receptacle = planner.get("coordinateReceptacleObjectId")
            if receptacle:
                named.append((receptacle[0], coordinate_position(receptacle[1])))
            if (planner["action"] == "PickupObject" and receptacle and isinstance(object_id, str)
                    and object_id not in picked):
                picked.add(object_id)
                name, where = canonical(object_type(object_id)), canonical(receptacle[0])
                if name is not None and where is not None and is_fixed_receptacle(where):
                    self._pair(name, id_position(object_id), self.receptacle(where,
                                                                              coordinate_position(receptacle[1])))
        for raw, position in named:
            name = canonical(raw)
            if name is None or name in FIXTURES.values() or name in map(sliced_name, SLICEABLE):
                continue
            if is_place(name):
                self.receptacle(name, position)
            elif name not in posed:
                self._index(self.objects, name, position)

    def _pair(self, name: str, position: Position, receptacle: int) -> None:
        rounded = [round(value, 2) for value in position]
        if [name, *rounded, receptacle] not in self.pairs:
            self.pairs.append([name, *rounded, receptacle])

    def to_json(self) -> dict:
        return {"receptacles": self.receptacles, "objects": self.objects, "pairs": self.pairs}


def build_scene_table(sources: Iterable[str | Path]) -> dict:
    """The table of every floor plan named by the trajectories of the SPLITS that ``sources`` hold."""
    plans: dict[str, FloorPlanTable] = {}
    read = 0
    for source in sources:
        for split in SPLITS:
            try:
                trajectories = list(iter_raw_trajectories(source, split))
            except FileNotFoundError:
                continue
            read += len(trajectories)
            for _, traj in trajectories:
                if "plan" in traj:
                    plans.setdefault(str(traj["scene"]["floor_plan"]), FloorPlanTable()).add(traj)
    if not read:
        raise FileNotFoundError("no " + " or ".join(SPLITS) + " trajectories in " + ", ".join(map(str, sources)))
    return {"version": TABLE_VERSION, "floor_plans": {name: plans[name].to_json() for name in sorted(plans)}}


@lru_cache(maxsize=4)
def _read_table(path: str) -> dict:
    data = read_json_object(Path(path).read_text(), f"{path} (scene table)")
    if data.get("version") != TABLE_VERSION or not isinstance(data.get("floor_plans"), dict):
        raise InvalidInput(f"{path}: not a version {TABLE_VERSION} scene table (rebuild it: python -m "
                           "hapfi_ros.alfred.scene_table)")
    return data["floor_plans"]


def load_scene_table(path: str | Path | None = None) -> dict[str, dict]:
    """Floor plan -> its table (``receptacles``, ``objects``, ``pairs``): ``path``, else the shipped one."""
    return _read_table(str(Path(path) if path is not None else find_shipped_path("config", TABLE_NAME)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hapfi_ros.alfred.scene_table", description=__doc__.split("\n")[0])
    parser.add_argument("sources", nargs="+", help="ALFRED json_2.1.0 archives or folders (each read for "
                                                   "the splits " + " and ".join(SPLITS) + " it holds)")
    parser.add_argument("--out", default=str(Path("config") / TABLE_NAME), help="where to write the table")
    args = parser.parse_args(argv)
    try:
        table = build_scene_table(args.sources)
    except FileNotFoundError as error:
        parser.error(str(error))
    Path(args.out).write_text(json.dumps(table, separators=(",", ":")) + "\n")
    plans = table["floor_plans"].values()
    print(f"{args.out}: {len(table['floor_plans'])} floor plans, {sum(len(p['receptacles']) for p in plans)} "
          f"receptacles, {sum(len(p['pairs']) for p in plans)} pairs, {sum(len(p['objects']) for p in plans)} "
          f"other objects")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
