"""Run every issue-6 benchmark in one go and write benchmarks/results.json (``make bench``).

    .venv/bin/python benchmarks/run_all.py            # the figures (about 6 minutes on 2 quiet cores)
    .venv/bin/python benchmarks/run_all.py --quick    # tiny settings: checks the scripts, writes a temp file
    .venv/bin/python benchmarks/run_all.py --only latency flops

Quote figures from a full run on a quiet machine only (the machine and its load are stored with them).
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime

import flops
import latency
import replay
import ros_overhead
import scaling
import threads
import training
from common import (
    RESULTS,
    describe_machine,
    load_results,
    machine,
    results_path,
    save_result,
    standard_arguments,
    write_results,
)
from report import markdown, update_readme

BENCHMARKS = {"latency": latency, "flops": flops, "ros_overhead": ros_overhead, "replay": replay,
              "training": training, "scaling": scaling, "threads": threads}


def main() -> int:
    parser = standard_arguments(__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), help="run only these benchmarks")
    arguments = parser.parse_args()
    out = results_path(arguments.quick, arguments.out)
    names = arguments.only or list(BENCHMARKS)
    if not arguments.only and out.exists():  # a full run replaces every figure it makes (soak.py's stay)
        kept = {name: entry for name, entry in load_results(out).items() if name not in (*BENCHMARKS, "run")}
        write_results(kept, out)
    info = machine()
    print(f"benchmarks {', '.join(names)} on {describe_machine(info)}; results -> {out}", flush=True)
    started = time.perf_counter()
    seconds = {}
    for name in names:
        began = time.perf_counter()
        BENCHMARKS[name].run(arguments.quick, out)
        seconds[name] = round(time.perf_counter() - began, 1)
        print(f"[{name} took {seconds[name]:.1f} s]\n", flush=True)
    total = round(time.perf_counter() - started, 1)
    save_result("run", {"machine": info, "quick": arguments.quick, "finished_utc": datetime.now(UTC).isoformat(),
                        "seconds": seconds, "total_s": total}, out)
    print(f"all done in {total:.1f} s: {json.dumps(seconds)}; results in {out}")
    if out.resolve() == RESULTS.resolve():
        update_readme(load_results(out))
        print("figures written into benchmarks/README.md")
    else:
        figures = out.parent / "figures.md"
        figures.write_text(markdown(load_results(out)))
        print(f"figures (Markdown) in {figures}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
