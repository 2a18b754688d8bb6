"""Bounded soak of the planner node: >= 10,000 camera + detections frames, executed reports every 1-2 s.

A planner process (entry point, random-weight checkpoint of the chosen preset and row) on its own
ROS_DOMAIN_ID; this script is the robot: 300x300 rgb8 frames stamped at 30 Hz of stamp time, published
as fast as the machine allows, with an executed report every 1 to 2 s of stamp time. It prints frames
in (received by the planner), steps planned, frames dropped (unpaired in the planner, lost between the
processes) and the planner's resident memory after a warm-up and at the end.

    .venv/bin/python benchmarks/soak.py                 # 10,000 frames (a few minutes on 2 cores)
    .venv/bin/python benchmarks/soak.py --frames 300    # only check that it works
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import describe_machine, machine, random_checkpoint, results_path, save_result  # noqa: E402

from test.ros_helpers import (  # noqa: E402
    Robot,
    drive_load,
    planner_params,
    ros_env,
    rss_mib,
    start_planner,
    stop_process,
)

SOAK_FRAMES = 10_000
WARMUP_FRAMES = 300


def counters(robot: Robot, steps_at_least: int) -> dict[str, str]:
    return robot.fresh_diagnostics(lambda d: int(d["steps_planned"]) >= steps_at_least, 30)


def main() -> int:
    from common import standard_arguments

    parser = standard_arguments(__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=SOAK_FRAMES, help=f"frames to publish (default {SOAK_FRAMES})")
    parser.add_argument("--size", type=int, default=300, help="image side in pixels (default 300)")
    parser.add_argument("--preset", default="small", help="model preset of the random checkpoint (default small)")
    parser.add_argument("--row", default="full", help="Table 1 row of the random checkpoint (default full)")
    parser.add_argument("--checkpoint", type=Path, help="use this checkpoint folder instead of a random one")
    parser.add_argument("--image-reliability", choices=("best_effort", "reliable"), default="best_effort",
                        help="the planner's camera QoS (default best_effort, as on a robot)")
    options = parser.parse_args()
    frames = 300 if options.quick else options.frames
    if frames < 1:
        parser.error("--frames must be at least 1")
    info = machine()
    print(f"machine: {describe_machine(info)}")
    with tempfile.TemporaryDirectory(prefix="hapfi-soak-") as tmp:
        tmp_path = Path(tmp)
        checkpoint = options.checkpoint or random_checkpoint(tmp_path / "checkpoint", options.preset, options.row)
        domain = 150 + os.getpid() % 80
        env = ros_env(tmp_path, domain)
        params = planner_params(tmp_path / "params.yaml", checkpoint, image_reliability=options.image_reliability)
        log = tmp_path / "planner.log"
        planner = start_planner(env, params, log)
        robot = Robot(domain, "soak_robot")
        try:
            robot.wait_for_planner()
            warmup = drive_load(robot, WARMUP_FRAMES, size=options.size, seed=1)
            before = counters(robot, warmup["reports"] + 1)
            rss_start = rss_mib(planner.pid)
            started = time.monotonic()
            result = drive_load(robot, frames, size=options.size, seed=2, answer_timeout=300)
            elapsed = time.monotonic() - started
            planned = warmup["reports"] + 1 + result["reports"] + 1
            after = counters(robot, planned)
            rss_end = rss_mib(planner.pid)
        finally:
            robot.close()
            status = stop_process(planner)
        if status != 0 or "Traceback" in log.read_text():
            print(log.read_text(), file=sys.stderr)
            print(f"soak: the planner exited with {status}", file=sys.stderr)
            return 1

    def delta(key: str) -> int:
        return int(after[key]) - int(before[key])

    steps = [reply["step"] for reply in result["replies"]]
    answered_once = steps == list(range(result["reports"] + 1))
    received = delta("frames_received")
    figures = {
        "frames_published": frames, "frames_in": received, "lost_in_transport": frames - received,
        "dropped_unpaired": delta("frames_dropped"), "duplicates": delta("duplicate_frames"),
        "out_of_order": delta("out_of_order_frames"), "reports": result["reports"],
        "steps_planned": delta("steps_planned"),
        "stale_steps": delta("stale_frame_steps"), "inputs_rejected": delta("inputs_rejected"),
        "every_report_answered_once": answered_once, "publish_s": round(result["published_s"], 2),
        "elapsed_s": round(elapsed, 2), "latency_p50_ms": after["latency_p50_ms"],
        "latency_p99_ms": after["latency_p99_ms"], "rss_start_mib": round(rss_start, 1),
        "rss_end_mib": round(rss_end, 1), "image_size": options.size,
        "checkpoint": str(options.checkpoint or f"random {options.preset}/{options.row}"),
        "image_reliability": options.image_reliability,
    }
    print(f"frames in {received} of {frames} published in {figures['publish_s']} s "
          f"({figures['lost_in_transport']} lost between the processes, {figures['dropped_unpaired']} dropped "
          f"unpaired in the planner); steps planned {figures['steps_planned']} for {result['reports']} reports "
          f"({'each answered once' if answered_once else 'NOT each answered once'}, {figures['stale_steps']} stale); "
          f"latency p50 {figures['latency_p50_ms']} ms p99 {figures['latency_p99_ms']} ms; "
          f"planner RSS start {figures['rss_start_mib']} MiB, end {figures['rss_end_mib']} MiB")
    if frames >= SOAK_FRAMES and not options.quick:
        out = results_path(False, options.out)
        save_result("soak", {"machine": info, **figures}, out)
        print(f"saved to {out}")
    return 0 if answered_once else 1


if __name__ == "__main__":
    sys.exit(main())
