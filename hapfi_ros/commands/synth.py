"""``hapfi synth`` (rendered episode bags for real ALFRED trajectories) and ``hapfi convert`` (real frames)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

from hapfi_ros.alfred.trajectories import load_episodes, spread_over_task_types
from hapfi_ros.cameras import add_camera_arg, add_scene_style_arg
from hapfi_ros.commands.common import add_alfred_args, add_navigate_arg, print_json_last
from hapfi_ros.errors import InvalidInput

if TYPE_CHECKING:
    from hapfi_ros.alfred.synth import SyntheticEpisode

GRID_COLUMNS = 4


def bag_folder_name(episode_id: str) -> str:
    """A safe folder name for an episode id (``trial_T2019...:0`` -> ``trial_T2019..._0``)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", episode_id)


def write_bags(episodes: list[SyntheticEpisode], out: Path, description: str) -> list[Path]:
    """Write each episode as ``out/<safe episode id>`` with a progress bar."""
    from tqdm import tqdm

    from hapfi_ros.alfred.bags import write_episode_bag

    out.mkdir(parents=True, exist_ok=True)
    return [write_episode_bag(out / bag_folder_name(episode.episode_id), episode)
            for episode in tqdm(episodes, desc=description, unit="episode")]


def write_grid(path: Path, episodes: list[SyntheticEpisode], per_episode: int = GRID_COLUMNS,
               rows: int = 3) -> Path:
    """A PNG of a few steps of some episodes, detection boxes drawn (one row per episode); the first
    episode with an injected failure comes first, showing the failure and its recovery."""
    import cv2
    import numpy as np

    from hapfi_ros.alfred.render import draw_boxes

    tiles = []
    ordered = sorted(episodes, key=lambda e: not e.metadata.get("failures"))
    for episode in ordered[:rows]:
        last = len(episode.steps) - 1
        wanted = [int(i) for i in np.linspace(0, last, per_episode).round()]
        if episode.metadata.get("failures"):
            failed = episode.metadata["failures"][0]["step"]
            wanted = [failed, failed + 1, failed - 1, last, failed + 2, *wanted]
        picks = sorted(list(dict.fromkeys(i for i in [*wanted, *range(last + 1)] if 0 <= i <= last))[:per_episode])
        row = []
        for index in picks:
            step = episode.steps[int(index)]
            tile = draw_boxes(step.image, step.detections["detections"])
            caption = f"{step.step}: {step.expert.words()}" + (" (recovery)" if step.recovery else "")
            cv2.putText(tile, caption[:40], (3, tile.shape[0] - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)
            row.append(tile)
        row += [np.zeros_like(row[0])] * (per_episode - len(row))
        tiles.append(np.hstack(row))
    if not tiles:
        raise InvalidInput("no episodes to draw a grid from")
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack(tiles), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path


def _check_out(out: Path) -> None:
    if out.is_dir() and any((child / "metadata.yaml").is_file() for child in out.iterdir()):
        raise InvalidInput(f"output folder {out} already holds bags; remove them or choose another --out")
    if out.exists() and not out.is_dir():
        raise InvalidInput(f"--out {out} is a file, not a folder")


def run_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from hapfi_ros.alfred.synth import Appearance, load_scene_objects, render_episode

    out = Path(args.out)
    _check_out(out)
    scene_objects = load_scene_objects(args.scene_objects, args.alfred_dir)
    if args.every < 1:
        raise InvalidInput(f"--every must be at least 1, got {args.every}")
    episodes = spread_over_task_types(load_episodes(args.alfred_dir, args.split, args.navigate_target),
                                      args.limit)[::args.every]
    if not episodes:
        raise InvalidInput(f"no episodes in split {args.split!r} of {args.alfred_dir}")
    appearance = Appearance(args.camera, args.scene_style)
    rendered = [render_episode(e, args.seed, args.size, args.failure_rate, scene_objects, appearance)
                for e in tqdm(episodes, desc="render", unit="episode")]
    bags = write_bags(rendered, out, "write")
    result = {"bags": len(bags), "out": str(out), "steps": sum(len(e.steps) for e in rendered),
              "failures": sum(len(e.metadata["failures"]) for e in rendered),
              "episodes_with_failures": sum(bool(e.metadata["failures"]) for e in rendered),
              "task_types": len({e.metadata["task_type"] for e in rendered}),
              "bytes": sum(f.stat().st_size for bag in bags for f in bag.iterdir())}
    if args.grid:
        result["grid"] = str(write_grid(Path(args.grid), rendered))
    print(f"wrote {len(bags)} episode bags to {out}")
    if args.json:
        print_json_last(result)
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from hapfi_ros.alfred.convert import convert_episodes, load_detections

    out = Path(args.out)
    _check_out(out)
    detections = load_detections(args.detections) if args.detections else None
    episodes = convert_episodes(args.alfred_dir, args.images_dir, args.split, detections, args.navigate_target,
                                args.limit)
    if not episodes:
        raise InvalidInput(f"no episodes in split {args.split!r} of {args.alfred_dir}")
    bags = write_bags(episodes, out, "convert")
    print(f"wrote {len(bags)} episode bags to {out}")
    if args.json:
        print_json_last({"bags": len(bags), "out": str(out), "steps": sum(len(e.steps) for e in episodes)})
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    synth = subparsers.add_parser(
        "synth", help="render synthetic episode bags for real ALFRED trajectories",
        description="Render egocentric frames and detections for real ALFRED sub-goal sequences, with "
                    "injected failures, as one rosbag2 MCAP bag folder per episode.")
    add_alfred_args(synth)
    synth.add_argument("--out", required=True, help="folder to write the bag folders into (new or empty)")
    synth.add_argument("--limit", type=int, help="only N episodes, spread over the seven task types")
    synth.add_argument("--every", type=int, default=1, metavar="K",
                       help="then keep every K-th of them, in that order (e.g. a 1-in-5 sample of a protocol set, "
                            "each bag the same as in the whole set); default 1: all")
    synth.add_argument("--failure-rate", type=float, default=0.0,
                       help="probability that an episode gets injected failures (default 0)")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument("--size", type=int, default=300, help="image width and height in pixels (default 300)")
    synth.add_argument("--scene-objects", help="scene_objects.json (default: the one beside the ALFRED data)")
    add_scene_style_arg(synth)
    add_camera_arg(synth)
    synth.add_argument("--grid", help="also write a PNG grid of a few rendered steps with their boxes")
    synth.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    add_navigate_arg(synth)
    synth.set_defaults(func=run_synth)

    convert = subparsers.add_parser(
        "convert", help="episode bags from ALFRED's real raw frames",
        description="Write episode bags from ALFRED raw images (RAW/<split>/<task>/<trial>/raw_images/"
                    "<image>.jpg|.png) for the frames where each sub-goal starts.")
    add_alfred_args(convert)
    convert.add_argument("--images-dir", required=True, help="folder holding <split>/<task>/<trial>/raw_images")
    convert.add_argument("--out", required=True, help="folder to write the bag folders into (new or empty)")
    convert.add_argument("--detections", help="JSON file of detections per frame (format: hapfi_ros.alfred.convert)")
    convert.add_argument("--limit", type=int, help="only the first N episodes")
    convert.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    add_navigate_arg(convert)
    convert.set_defaults(func=run_convert)
