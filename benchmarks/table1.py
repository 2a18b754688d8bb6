"""Table 1 on the synthetic protocol from the JSON that ``make evaluate`` wrote: one markdown table.

Usage: python benchmarks/table1.py .cache/results [--rows hapfi-lang-synth hapfi-current ...]

For each row: Total and recovery-step Total as the mean over the render seeds (300 px) with their
range, the 112 px render of seed 11, the frames ablation on seed 11 (each bag's frames and
detections taken from the next bag) and Total per step kind on seed 11.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROWS = ("hapfi-lang-synth", "hapfi-current", "hapfi-rgb-history", "hapfi-boxes", "hapfi-full")
KINDS = ("first_navigate", "later_navigate", "interaction", "stop", "recovery")


def spread(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.mean(values):.2f} ({min(values):.1f}-{max(values):.1f})"


def table(results: Path, rows: list[str]) -> str:
    lines = ["| row | Total, 3 seeds | recovery Total, 3 seeds | Total 112 px | Total, frames ablated | "
             + " | ".join(KINDS) + " |", "|---" * (5 + len(KINDS)) + "|"]
    for row in rows:
        seeds = [json.loads(path.read_text()) for path in sorted(results.glob(f"{row}-seed[0-9]*.json"))
                 if "ablate" not in path.name]
        if not seeds:
            print(f"no results for {row} in {results} (run make evaluate)", file=sys.stderr)
            continue
        first = seeds[0]
        cells = [f"`{row}`", spread([s["total"] for s in seeds]),
                 spread([s.get("recovery_total", 0.0) for s in seeds])]
        for name in (f"{row}-size112.json", f"{row}-seed11-ablate.json"):
            path = results / name
            cells.append(f"{json.loads(path.read_text())['total']:.2f}" if path.exists() else "-")
        cells += [f"{first['per_step_kind'][kind]['total']:.1f}" for kind in KINDS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="folder of the JSON results (.cache/results)")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), help="model folders to list")
    args = parser.parse_args()
    print(table(args.results, args.rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
