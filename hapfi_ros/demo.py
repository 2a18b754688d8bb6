"""``hapfi demo``: the main job. Planner + player over ROS, the bundled bags replayed, the score table; then
the same planner closed loop through the bundled episodes with failures injected; then both beside what the
full protocol gives.

Starts the planner (its ``planner`` entry point, as ``ros2 run`` would) with the shipped parameters
and model, replays the bundled episode bags with ``alfred_player --record`` and prints the player's score
table (teacher forced, the paper's metric); then runs the bags' episodes with ``alfred_sim --record``
(the planner's own sub-goals executed, failures injected at ``--failure-rate``, seed ``--seed``) and prints
each episode's outcome and the rollout table. Last, a table puts the demo's replay Total and closed-loop
task success beside the full protocol's (``bags/protocol.json``, copied from docs/results.md and
docs/closed_loop.md; the bundle is every 5th episode of the protocol's 150, bags/README.md) and says how to
rerun those. Shuts the planner down with SIGINT (then waits for it). Discovery stays on this machine
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) unless set otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hapfi_ros.errors import InvalidInput
from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model, find_shipped_path

SHUTDOWN_WAIT_S = 15.0
#: The full protocol's figures, beside the bundled bags.
PROTOCOL_FILE = "protocol.json"


def register(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser("demo", help="run the planner and replay the bundled bags through it (main job)")
    demo.add_argument("--bags", help="episode bag, folder of bags or shipped name (default: the bundled bags/)")
    demo.add_argument("--checkpoint", help=f"checkpoint folder or shipped name (default: {DEFAULT_MODEL})")
    demo.add_argument("--out", help="folder for the recorded plan bag and the ROS logs (default: a new temp folder)")
    demo.add_argument("--timeout", type=float, default=60.0,
                      help="seconds the player waits for the planner and for each answer (default 60)")
    demo.add_argument("--failure-rate", type=float, default=0.5,
                      help="share of the closed-loop episodes with injected failures (default 0.5)")
    demo.add_argument("--seed", type=int, default=0, help="world, frame and failure seed of the closed loop "
                                                          "(default 0)")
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


def _run_beside(planner: subprocess.Popen, planner_log: Path, command: list[str], env: dict[str, str]) -> int:
    """Run ``command`` to its end while the planner runs; its exit status (it is stopped if the planner ends)."""
    process = subprocess.Popen(command, env=env)
    try:
        while process.poll() is None:
            if planner.poll() is not None:
                raise InvalidInput(f"the planner exited with code {planner.returncode}:\n"
                                   f"{planner_log.read_text()[-2000:]}")
            time.sleep(0.2)
    finally:
        status = _stop(process)
    return status


def load_protocol() -> dict:
    """The full protocol's figures (``bags/protocol.json``), with the file's ``path`` and its shipped ``name``
    (what the demo prints: it resolves from any directory, and the printed lines stay as long as they are
    whatever the checkout's path)."""
    path = find_shipped_path("bags", PROTOCOL_FILE)
    return {**json.loads(path.read_text()), "path": str(path), "name": f"bags/{PROTOCOL_FILE}"}


def comparison_table(replay: dict, closed: dict, failure_rate: float, seed: int, protocol: dict,
                     checkpoint: str) -> str:
    """The demo's replay Total and closed-loop task success (``Scorer.summary``, ``outcomes.summarize``)
    beside the full protocol's for ``checkpoint`` (a model name), and how to rerun the protocol."""
    taught, looped = protocol["replay"], protocol["closed_loop"]
    taught_row, looped_row = taught["checkpoints"].get(checkpoint), looped["checkpoints"].get(checkpoint)
    rows = [("", f"this demo ({replay['episodes']} bundled episodes)",
             "the full protocol"),
            ("replay Total", f"{replay['total']:.2f} ({replay['steps']} steps)",
             f"{taught_row['total']:.2f} ({taught['episodes']} episodes x {len(taught['seeds'])} render seeds)"
             if taught_row else "-"),
            ("  recovery steps", f"{replay['recovery_total']:.2f} ({replay['recovery_steps']} steps)",
             f"{taught_row['recovery_total']:.2f}" if taught_row else "-"),
            (f"closed loop at {failure_rate:g}, seed {seed}",
             f"{closed['episodes_succeeded']} of {closed['episodes']} tasks ({closed['success_rate']:.1f} %)",
             f"{looped_row['success']:.1f} % of {looped['episodes']} tasks (at {looped['failure_rate']:g}, seed "
             f"{looped['seed']})" if looped_row
             else "-"),
            ("  failure episodes recovered", f"{closed['episodes_recovered']} of {closed['episodes_with_failures']}",
             f"{looped_row['episodes_recovered']} of {looped_row['episodes_with_failures']}" if looped_row else "-")]
    widths = [max(len(row[column]) for row in rows) for column in range(2)]
    lines = [f"{label:<{widths[0]}}  {demo:<{widths[1]}}  {full}".rstrip() for label, demo, full in rows]
    if not (taught_row or looped_row):
        lines.append(f"no protocol figures for {checkpoint} in {protocol['name']}")
    lines += [f"the protocol's figures: {taught['source'].split(',')[0]} (Table 1) and "
              f"{looped['source'].split(',')[0]}, copied in {protocol['name']}",
              f"rerun them: `{taught['rerun']}` (teacher forced),",
              f"  `{looped['rerun']}` (closed loop)",
              f"({replay['episodes']} episodes leave several points of sampling noise either way)"]
    return "\n".join(lines)


def run_demo(args: argparse.Namespace) -> int:
    bags = find_shipped_path("bags", args.bags or "")
    checkpoint = find_shipped_model(args.checkpoint or "")
    params = find_shipped_path("config", "planner.yaml")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hapfi-demo-"))
    record, closed_loop = out / "plans", out / "closed_loop"
    for folder in (record, closed_loop):
        if folder.exists():
            raise InvalidInput(f"{folder} exists; give another --out")
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_LOG_DIR", str(out / "ros_log"))
    planner_log = out / "planner.log"
    print(f"planner: {checkpoint} (log {planner_log}); bags: {bags}", flush=True)
    with planner_log.open("w") as log:
        planner = subprocess.Popen([str(entry_point("planner")), "--ros-args", "--params-file", str(params),
                                    "-p", f"checkpoint:={checkpoint}"], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        status = _run_beside(planner, planner_log, [str(entry_point("alfred_player")), "--episode", str(bags),
                                                    "--record", str(record), "--timeout", str(args.timeout)], env)
        print(f"recorded plans: {record} (score again with: hapfi score {record})", flush=True)
        if status == 0:
            print(f"\nclosed loop: the planner's own sub-goals executed in the simulated world of each episode "
                  f"(alfred_sim), failures injected at rate {args.failure_rate:g}", flush=True)
            status = _run_beside(planner, planner_log, [
                str(entry_point("alfred_sim")), "--episode", str(bags), "--failure-rate", str(args.failure_rate),
                "--seed", str(args.seed), "--record", str(closed_loop), "--timeout", str(args.timeout)], env)
    finally:
        planner_status = _stop(planner)
    if status == 0:
        from hapfi_ros.evaluation.outcomes import summarize
        from hapfi_ros.evaluation.recording import read_plan_bags

        print(f"recorded closed loop: {closed_loop} (hapfi score {closed_loop})\n")
        replay = read_plan_bags([record]).scorer().summary("recorded")
        closed = summarize(read_plan_bags([closed_loop]).outcomes)
        print(comparison_table(replay, closed, args.failure_rate, args.seed, load_protocol(), checkpoint.name))
    if planner_status not in (0, -signal.SIGINT):
        print(f"planner exited with code {planner_status}; see {planner_log}", file=sys.stderr)
    return status
