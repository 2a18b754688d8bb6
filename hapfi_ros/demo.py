"""``hapfi demo``: the main job. Planner + player over ROS, the bundled bags replayed, the score table.

Starts the planner (its ``planner`` entry point, as ``ros2 run`` would) with the shipped parameters
and model, replays the bundled episode bags with ``alfred_player --record``, prints the player's score
table and the recorded bag's path, and shuts the planner down with SIGINT (then waits for it).
Discovery stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) unless set otherwise.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model, find_shipped_path
from hapfi_ros.subgoal import InvalidInput

SHUTDOWN_WAIT_S = 15.0


def register(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser("demo", help="run the planner and replay the bundled bags through it (main job)")
    demo.add_argument("--bags", help="episode bag or folder of bags (default: the bundled bags/)")
    demo.add_argument("--checkpoint", help=f"model folder (default: the shipped models/{DEFAULT_MODEL})")
    demo.add_argument("--out", help="folder for the recorded plan bag and the ROS logs (default: a new temp folder)")
    demo.add_argument("--timeout", type=float, default=60.0,
                      help="seconds the player waits for the planner and for each answer (default 60)")
    demo.set_defaults(func=run_demo)


def entry_point(name: str) -> Path:
    """The console script ``name`` installed beside this ``hapfi`` (venv bin/ or colcon lib/hapfi_ros/)."""
    for folder in (Path(sys.argv[0]).resolve().parent, Path(sys.executable).parent):
        candidate = folder / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"entry point {name!r} not found; install the package (pip install -e . or colcon)")
    return Path(found)


def _stop(process: subprocess.Popen) -> int:
    """SIGINT, then wait; SIGKILL only if it does not stop in time."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=SHUTDOWN_WAIT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def run_demo(args: argparse.Namespace) -> int:
    bags = Path(args.bags) if args.bags else find_shipped_path("bags")
    checkpoint = Path(args.checkpoint) if args.checkpoint else find_shipped_model(DEFAULT_MODEL)
    if not checkpoint.is_dir():
        raise InvalidInput(f"checkpoint {checkpoint} is not a folder")
    params = find_shipped_path("config", "planner.yaml")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hapfi-demo-"))
    record = out / "plans"
    if record.exists():
        raise InvalidInput(f"{record} exists; give another --out")
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_LOG_DIR", str(out / "ros_log"))
    planner_log = out / "planner.log"
    print(f"planner: {checkpoint} (log {planner_log}); bags: {bags}", flush=True)
    with planner_log.open("w") as log:
        planner = subprocess.Popen([str(entry_point("planner")), "--ros-args", "--params-file", str(params),
                                    "-p", f"checkpoint:={checkpoint}"], env=env, stdout=log, stderr=subprocess.STDOUT)
    player = None
    try:
        player = subprocess.Popen([str(entry_point("alfred_player")), "--episode", str(bags), "--record", str(record),
                                   "--timeout", str(args.timeout)], env=env)
        while player.poll() is None:
            if planner.poll() is not None:
                _stop(player)
                raise InvalidInput(f"the planner exited with code {planner.returncode}:\n"
                                   f"{planner_log.read_text()[-2000:]}")
            time.sleep(0.2)
    finally:
        player_status = _stop(player) if player is not None else 1
        planner_status = _stop(planner)
    print(f"recorded plans: {record} (score again with: hapfi score {record})")
    if planner_status not in (0, -signal.SIGINT):
        print(f"planner exited with code {planner_status}; see {planner_log}", file=sys.stderr)
    return player_status
