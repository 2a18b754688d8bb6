"""The recorded plan bag: what the planner answered, beside the truth, paired by (episode, step).

A plan bag (rosbag2 MCAP, written with :class:`~hapfi_ros.alfred.bags.BagWriter`) holds
``alfred/episode`` (episode metadata), every ``hapfi/subgoal`` the player received and, for each,
the matching ``alfred/expert_subgoal`` (same ``episode`` and ``step`` keys, ``"recovery": true`` on
recovery steps). :class:`PlanPairer` turns those messages into :class:`StepRecord` s for the Scorer,
both live in the player and offline in ``hapfi score``. A closed-loop plan bag (``alfred_sim``) has no
expert sub-goals: it holds the ``hapfi/executed`` reports of what was executed and each episode's
``alfred/outcome``, which the pairer collects for ``outcomes.summarize``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.metrics import Scorer, StepRecord
from hapfi_ros.evaluation.outcomes import OUTCOME_KEYS
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.topics import EPISODE, EXPERT_SUBGOAL, OUTCOME, SUBGOAL

PLAN_TOPICS = (EPISODE, SUBGOAL, EXPERT_SUBGOAL, OUTCOME)


def _step_key(data: dict[str, Any], topic: str) -> tuple[str, int]:
    episode, step = data.get("episode"), data.get("step")
    if not isinstance(episode, str) or not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise InvalidInput(f"{topic} message without a string 'episode' and a step number: {data!r:.120}")
    return episode, step


class PlanPairer:
    """Collects plan-bag messages and pairs plans with expert sub-goals by ``(episode, step)``."""

    def __init__(self) -> None:
        self.task_types: dict[str, str] = {}
        self.plans: dict[tuple[str, int], SubGoal] = {}
        self.experts: dict[tuple[str, int], tuple[SubGoal, bool]] = {}
        self.duplicate_plans = 0
        #: The ``alfred/outcome`` of every closed-loop episode, in order.
        self.outcomes: list[dict[str, Any]] = []

    def add(self, topic: str, text: str) -> None:
        """One message of a plan bag (other topics are ignored)."""
        if topic not in PLAN_TOPICS:
            return
        data = read_json_object(text, f"{topic} message")
        if topic == EPISODE:
            if not isinstance(data.get("episode"), str):
                raise InvalidInput(f"{EPISODE} message without an 'episode' id: {text!r:.120}")
            self.task_types[data["episode"]] = str(data.get("task_type", "unknown"))
            return
        if topic == OUTCOME:
            missing = [key for key in OUTCOME_KEYS if key not in data]
            if missing:
                raise InvalidInput(f"{OUTCOME} message without {', '.join(missing)}: {text!r:.120}")
            self.outcomes.append(data)
            return
        key = _step_key(data, topic)
        subgoal = SubGoal.from_dict(data)
        if topic == EXPERT_SUBGOAL:
            self.experts[key] = (subgoal, bool(data.get("recovery", False)))
        elif key in self.plans:
            self.duplicate_plans += 1
        else:
            self.plans[key] = subgoal

    @property
    def unpaired_plans(self) -> int:
        return len(self.plans.keys() - self.experts.keys())

    @property
    def unanswered_steps(self) -> int:
        return len(self.experts.keys() - self.plans.keys())

    def records(self) -> list[StepRecord]:
        """One record per step that has both a plan and the expert's sub-goal."""
        return [StepRecord(episode, step, self.task_types.get(episode, "unknown"), self.plans[(episode, step)],
                           expert, recovery)
                for (episode, step), (expert, recovery) in sorted(self.experts.items())
                if (episode, step) in self.plans]

    def scorer(self) -> Scorer:
        scorer = Scorer()
        for record in self.records():
            scorer.add(record)
        return scorer


def read_plan_bags(folders: Iterable[str | Path]) -> PlanPairer:
    """Read recorded plan bags (each a rosbag2 folder) into one :class:`PlanPairer`."""
    from hapfi_ros.alfred.bags import iter_bag_messages

    pairer = PlanPairer()
    for folder in folders:
        for topic, _, msg in iter_bag_messages(folder):
            pairer.add(topic, msg.data)
    return pairer
