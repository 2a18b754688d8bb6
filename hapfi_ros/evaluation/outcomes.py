"""Task outcomes of closed-loop episodes (``EpisodeRun.outcome``, from ``hapfi rollout`` or an ``alfred_sim``
recording), scored over episodes.

Scores (``summarize``, percentages over episodes): success (every goal condition met at Stop), the mean
goal-condition ratio, steps per episode against the expert plan's, the failures injected (those the
planner met: a failure strikes the k-th Navigate or PickupObject it executes), and recovery: an episode
with at least one injected failure is recovered when its task still succeeds (``recovery_rate`` =
recovered / episodes with failures; ``failures_recovered`` counts the failures in those episodes).
"""

from __future__ import annotations

from collections.abc import Sequence
from statistics import fmean

from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.metrics import format_table

#: The keys of an ``alfred/outcome`` (``EpisodeRun.outcome``) that ``summarize`` reads.
OUTCOME_KEYS = ("episode", "task_type", "success", "goal_conditions", "steps", "expert_steps", "stopped",
                "failures_injected", "failures_planned", "precondition_failures")


def _percent(part: float, whole: float) -> float | None:
    return round(100.0 * part / whole, 2) if whole else None


def summarize(outcomes: Sequence[dict]) -> dict:
    """The rollout's scores (module docstring), overall and per task type."""
    if not outcomes:
        raise InvalidInput("no episodes to summarize")
    with_failures = [o for o in outcomes if o["failures_injected"]]
    without = [o for o in outcomes if not o["failures_injected"]]
    recovered = [o for o in with_failures if o["success"]]
    expert_steps = sum(o["expert_steps"] for o in outcomes)
    summary = {
        "episodes": len(outcomes),
        "episodes_succeeded": sum(o["success"] for o in outcomes),
        "success_rate": _percent(sum(o["success"] for o in outcomes), len(outcomes)),
        "goal_condition_rate": round(100.0 * fmean(o["goal_conditions"] for o in outcomes), 2),
        "steps_per_episode": round(fmean(o["steps"] for o in outcomes), 2),
        "expert_steps_per_episode": round(expert_steps / len(outcomes), 2),
        "steps_vs_expert": round(sum(o["steps"] for o in outcomes) / expert_steps, 3),
        "stopped_rate": _percent(sum(o["stopped"] for o in outcomes), len(outcomes)),
        "precondition_failures": sum(o["precondition_failures"] for o in outcomes),
        "failures_planned": sum(o["failures_planned"] for o in outcomes),
        "failures_injected": sum(o["failures_injected"] for o in outcomes),
        "episodes_with_failures": len(with_failures),
        "episodes_recovered": len(recovered),
        "failures_recovered": sum(o["failures_injected"] for o in recovered),
        "recovery_rate": _percent(len(recovered), len(with_failures)),
        "success_rate_without_failures": _percent(sum(o["success"] for o in without), len(without)),
    }
    by_type: dict[str, list[dict]] = {}
    for outcome in outcomes:
        by_type.setdefault(outcome["task_type"], []).append(outcome)
    summary["per_task_type"] = {
        task_type: {"episodes": len(group), "success_rate": _percent(sum(o["success"] for o in group), len(group)),
                    "goal_condition_rate": round(100.0 * fmean(o["goal_conditions"] for o in group), 2)}
        for task_type, group in sorted(by_type.items())}
    return summary


#: The columns of a rollout table (``metrics.format_table``): (heading, summary key).
OUTCOME_COLUMNS: tuple[tuple[str, str], ...] = (
    ("Success", "success_rate"), ("GC", "goal_condition_rate"), ("Steps", "steps_per_episode"),
    ("Expert steps", "expert_steps_per_episode"), ("Failures", "failures_injected"),
    ("Recovered", "episodes_recovered"), ("Recovery %", "recovery_rate"))


def format_summary(name: str, summary: dict) -> str:
    """The rollout table of one planner's ``summarize`` and its success per task type."""
    return "\n".join([format_table([(name, summary)], columns=OUTCOME_COLUMNS), "", "per task type:",
                      format_table(sorted(summary["per_task_type"].items()), title="task type",
                                   columns=OUTCOME_COLUMNS[:2])])


def describe_outcome(outcome: dict) -> str:
    """One line on an ``EpisodeRun.outcome``: the task's result, its goal conditions, steps and failures."""
    how = "succeeded" if outcome["success"] else "stopped, task not done" if outcome["stopped"] else (
        f"failed: step limit {outcome['step_limit']} reached")
    return (f"{outcome['episode']}: {how}; goal conditions {outcome['conditions_met']}/{outcome['conditions']}, "
            f"{outcome['steps']} steps (expert {outcome['expert_steps']}), {outcome['failures_injected']} "
            f"failure(s) injected, {outcome['precondition_failures']} sub-goal(s) refused")
