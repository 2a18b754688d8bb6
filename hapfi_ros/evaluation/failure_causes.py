"""Why closed-loop episodes failed, read off their traces (``hapfi rollout --trace``, ``EpisodeRun.trace``).

Each failed episode gets the first cause of this list that its trace shows (``failure_cause``):
- ``refusal_loop``: it ran out of steps with at least ``LOOP_REFUSALS`` sub-goals refused;
- ``step_limit``: it ran out of steps otherwise (wandering, repeating what succeeds);
- ``hidden``: a sub-goal was refused because its object lay behind a closed door (``inside_closed``) and the
  episode stopped without the expert's objects in hand at some point;
- ``wrong_object``: a class the expert picks up was never picked up (a Cup for "a mug"; either knife counts);
- ``wrong_receptacle``: the expert's last receptacle was never put into;
- ``missing_change``: a switch, slice or fridge close of the expert plan (heat, clean, cool, slice, the lamp)
  never done;
- ``other``: the right classes and changes, yet a goal condition unmet (another instance, an order, a
  second object put twice, a failure that struck and was not noticed).

``python -m hapfi_ros.evaluation.failure_causes TRACE [TRACE ...]``: one row of causes per trace (and, with
two, how many episodes each completes that the other does not).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.metrics import format_table

LOOP_REFUSALS = 5
CAUSES = ("refusal_loop", "step_limit", "hidden", "wrong_object", "wrong_receptacle", "missing_change", "other")
#: Knives slice alike: picking up either is picking up "a knife".
SAME_CLASS = {"ButterKnife": "Knife"}


def read_traces(path: str | Path) -> list[dict]:
    """The episode traces of a ``--trace`` JSON-lines file."""
    try:
        with open(path) as lines:
            numbered = [(number, line) for number, line in enumerate(lines, 1) if line.strip()]
    except OSError as error:
        raise InvalidInput(f"cannot read the trace {path}: {error.strerror}") from None
    traces = []
    for number, line in numbered:
        try:
            traces.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise InvalidInput(f"{path} line {number}: not JSON ({error.msg}); pass a hapfi rollout --trace "
                               "file") from None
    if not traces or not all(isinstance(t, dict) and {"steps", "expert_plan", "outcome"} <= t.keys() for t in traces):
        raise InvalidInput(f"{path} holds no hapfi rollout --trace episodes (steps, expert_plan, outcome)")
    return traces


def _words(subgoal: str) -> tuple[str, str, str]:
    action, *rest = subgoal.split()
    return action, rest[0] if rest else "", rest[1] if len(rest) > 1 else ""


def is_change(words: tuple[str, str, str]) -> bool:
    """A sub-goal whose effect a goal condition may need (``goals.Changes``): switching, slicing, closing the
    fridge (what cools)."""
    action, name, _ = words
    return action in ("ToggleObjectOn", "ToggleObjectOff", "SliceObject") or (action, name) == ("CloseObject",
                                                                                                  "Fridge")


def failure_cause(trace: dict) -> str:
    """The cause of a failed episode (module docstring); "" for an episode that succeeded."""
    outcome = trace["outcome"]
    if outcome["success"]:
        return ""
    if not outcome["stopped"] and outcome["steps"] < outcome["step_limit"]:
        raise InvalidInput(f"episode {trace.get('episode')} is not over: no Stop and steps left")
    steps = trace["steps"]
    refusals = [step for step in steps if not step["success"]]
    if not outcome["stopped"]:
        return "refusal_loop" if len(refusals) >= LOOP_REFUSALS else "step_limit"
    done = [_words(step["subgoal"]) for step in steps if step["success"]]
    expert = [_words(subgoal) for subgoal in trace["expert_plan"]]
    picked = {SAME_CLASS.get(name, name) for action, name, _ in done if action == "PickupObject"}
    wanted = {SAME_CLASS.get(name, name) for action, name, _ in expert if action == "PickupObject"}
    if any(step.get("reason") == "inside_closed" for step in refusals) and not wanted <= picked:
        return "hidden"
    if not wanted <= picked:
        return "wrong_object"
    puts = [receptacle for action, _, receptacle in expert if action == "PutObject"]
    if puts and puts[-1] not in {receptacle for action, _, receptacle in done if action == "PutObject"}:
        return "wrong_receptacle"
    if not set(filter(is_change, expert)) <= set(filter(is_change, done)):
        return "missing_change"
    return "other"


def cause_counts(traces: Iterable[dict]) -> Counter:
    """How many failed episodes have each cause."""
    return Counter(cause for cause in map(failure_cause, traces) if cause)


def causes_table(named: Sequence[tuple[str, list[dict]]]) -> str:
    """One row per trace: its failed episodes by cause, all failed, all episodes."""
    columns = [(cause, cause) for cause in CAUSES] + [("failed", "failed"), ("episodes", "episodes")]
    rows = []
    for name, traces in named:
        counts = cause_counts(traces)  # each trace classified once
        rows.append((name, {**{cause: counts[cause] for cause in CAUSES}, "failed": sum(counts.values()),
                            "episodes": len(traces)}))
    return format_table(rows, "Trace", columns)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hapfi_ros.evaluation.failure_causes",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("traces", nargs="+", type=Path, help="hapfi rollout --trace files (JSON lines)")
    options = parser.parse_args(argv)
    try:
        named = [(path.stem, read_traces(path)) for path in options.traces]
    except InvalidInput as error:
        parser.error(str(error))
    print(causes_table(named))
    if len(named) == 2:
        (first, a), (second, b) = named
        done_a = {t["episode"] for t in a if t["outcome"]["success"]}
        done_b = {t["episode"] for t in b if t["outcome"]["success"]}
        print(f"\ncompleted by {first} only: {len(done_a - done_b)}; by {second} only: {len(done_b - done_a)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
