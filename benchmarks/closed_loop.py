"""Closed-loop task success against the failure rate, per planner, from ``hapfi rollout --json``.

Usage: python benchmarks/closed_loop.py [--results .cache/closed_loop] [--plot docs/closed_loop.png]

Runs ``hapfi rollout`` for each planner and failure rate (valid_seen, 120 episodes spread over the task
types, seed 0 by default) unless its JSON is already in ``--results`` (``--rerun`` runs them again), keeps
each run's JSON last line and the wall time there, prints the success table (markdown) with the tasks
each failure rate costs every planner, the full row's lead over the language row split into those parts,
and plots success rate against failure rate.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VALID_SEEN_TAR = REPO.parent / "shared" / "data" / "alfred" / "alfred-json_2.1.0-valid_seen.tar.xz"
HAPFI = Path(sys.executable).parent / "hapfi"
#: (row name, ``hapfi rollout`` arguments that choose the planner).
ROLLOUT_ROWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("hapfi-full", ("--checkpoint", "models/hapfi-full")),
    ("hapfi-lang-synth", ("--checkpoint", "models/hapfi-lang-synth")),
    ("film", ("--planner", "film")),
    ("oracle-template", ("--planner", "oracle-template")),
    ("expert", ("--planner", "expert")),
)
RATES = (0.0, 0.1, 0.3, 0.5)


def result_path(args: argparse.Namespace, name: str, rate: float) -> Path:
    return args.results / f"{name}-n{args.limit}-seed{args.seed}-rate{rate:g}.json"


def run_rollout(args: argparse.Namespace, name: str, planner: tuple[str, ...], rate: float) -> dict:
    """One ``hapfi rollout --json``: its last line, with the run's wall time (``wall_s``)."""
    command = [str(HAPFI), "rollout", *planner, "--alfred-dir", str(args.alfred_dir), "--split", "valid_seen",
               "--limit", str(args.limit), "--seed", str(args.seed), "--failure-rate", str(rate), "--json"]
    print(f"{name} at failure rate {rate:g}: {' '.join(command[1:])}", flush=True)
    started = time.monotonic()
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise SystemExit(f"{name} at rate {rate:g} failed ({result.returncode}):\n{result.stderr[-2000:]}")
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    summary["wall_s"] = round(time.monotonic() - started, 1)
    return summary


def collect(args: argparse.Namespace) -> dict[str, dict[float, dict]]:
    """Every planner's summary at every rate, run where missing (or with ``--rerun``)."""
    args.results.mkdir(parents=True, exist_ok=True)
    found: dict[str, dict[float, dict]] = {}
    for name, planner in ROLLOUT_ROWS:
        for rate in args.rates:
            path = result_path(args, name, rate)
            if args.rerun or not path.exists():
                path.write_text(json.dumps(run_rollout(args, name, planner, rate), sort_keys=True) + "\n")
            found.setdefault(name, {})[rate] = json.loads(path.read_text())
    return found


def table(found: dict[str, dict[float, dict]], rates: list[float]) -> str:
    """Success % per planner and rate, recovery (episodes with failures whose task still succeeds) and, with
    rate 0 among the rates, the tasks each rate's failures cost (its successes at 0 less those at the rate:
    an episode for which no failure is drawn runs exactly as at rate 0)."""
    failing = [rate for rate in rates if rate > 0]
    header = ["planner", *(f"success % at {rate:g}" for rate in rates), *(f"recovered at {rate:g}" for rate in failing),
              *(f"tasks lost at {rate:g}" for rate in failing if 0.0 in rates), "wall s (all rates)"]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for name, by_rate in found.items():
        runs = [by_rate[rate] for rate in rates]
        cells = [f"`{name}`", *(f"{run['success_rate']:.1f}" for run in runs)]
        cells += [f"{by_rate[rate]['episodes_recovered']}/{by_rate[rate]['episodes_with_failures']}"
                  for rate in failing]
        if 0.0 in rates:
            cells += [str(tasks_lost(by_rate, rate)) for rate in failing]
        cells.append(f"{sum(run.get('wall_s', 0.0) for run in runs):.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def tasks_lost(by_rate: dict[float, dict], rate: float) -> int:
    """Tasks a planner completes at failure rate 0 and not at ``rate`` (net, on the same episodes)."""
    return by_rate[0.0]["episodes_succeeded"] - by_rate[rate]["episodes_succeeded"]


def lead(found: dict[str, dict[float, dict]], rate: float, row: str = "hapfi-full",
         baseline: str = "hapfi-lang-synth") -> str:
    """``row``'s lead over ``baseline`` at ``rate`` in points, split into the lead at 0 and the tasks each loses
    to failures, and the most re-planning could give (``row`` losing nothing)."""
    first, second = found[row], found[baseline]
    episodes = first[rate]["episodes"]
    gained = first[rate]["episodes_succeeded"] - second[rate]["episodes_succeeded"]
    at_zero = first[0.0]["episodes_succeeded"] - second[0.0]["episodes_succeeded"]
    most = first[0.0]["episodes_succeeded"] - second[rate]["episodes_succeeded"]
    return (f"{row} over {baseline} at failure rate {rate:g}: {100 * gained / episodes:.1f} points ({gained} tasks "
            f"= {at_zero} at rate 0 + {tasks_lost(second, rate)} lost by {baseline} - {tasks_lost(first, rate)} lost "
            f"by {row}); losing none, at most {100 * most / episodes:.1f}")


def plot(found: dict[str, dict[float, dict]], rates: list[float], path: Path, caption: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6.5, 4.2))
    for name, by_rate in found.items():
        axis.plot(rates, [by_rate[rate]["success_rate"] for rate in rates], "-o", label=name)
    axis.set(xlabel="failure rate (share of episodes with injected failures)", ylabel="task success (%)",
             title="Closed loop on valid_seen: task success against injected failures", ylim=(0, 102))
    axis.set_xticks(rates)
    axis.grid(True, alpha=0.3)
    axis.legend(fontsize=8)
    figure.text(0.01, 0.005, caption, fontsize=6, color="grey")
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--alfred-dir", type=Path, default=VALID_SEEN_TAR, help="valid_seen json or .tar.xz")
    parser.add_argument("--limit", type=int, default=120, help="episodes per rollout (default 120)")
    parser.add_argument("--seed", type=int, default=0, help="world, frame and failure seed (default 0)")
    parser.add_argument("--rates", type=float, nargs="+", default=list(RATES), help="failure rates")
    parser.add_argument("--results", type=Path, default=REPO / ".cache" / "closed_loop",
                        help="folder of the rollout JSON (default .cache/closed_loop)")
    parser.add_argument("--rerun", action="store_true", help="run every rollout again")
    parser.add_argument("--plot", type=Path, default=REPO / "docs" / "closed_loop.png", help="figure to write")
    args = parser.parse_args()
    found = collect(args)
    print(table(found, args.rates))
    if 0.0 in args.rates and {"hapfi-full", "hapfi-lang-synth"} <= found.keys():
        for rate in (rate for rate in args.rates if rate > 0):
            print(lead(found, rate))
    first = next(iter(found.values()))[args.rates[0]]
    plot(found, args.rates, args.plot, f"hapfi rollout, {first['split']}, {first['episodes']} episodes, "
                                       f"seed {args.seed}, {first['size']} px frames")
    print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
