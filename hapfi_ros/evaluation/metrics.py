"""The metric every score of the project uses: per-step accuracy of action, object, receptacle.

Percentages are pooled over steps (every step of every episode weighs the same), as in the
paper's Table 1: ``total`` is the share of steps whose action, object and receptacle are all
right; ``plan_exact`` the share of episodes whose every step is right. Steps are paired with
the truth by ``(episode, step)``, never by order.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

from tqdm import tqdm

from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.errors import InvalidInput
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import ACTION_INDEX, ACTIONS

STEP_KINDS = ("first_navigate", "later_navigate", "interaction", "stop")
#: ``per_step_kind`` also counts the recovery steps (which are of one of the kinds too).
RECOVERY = "recovery"
FIELDS = ("actions", "objects", "receptacles")
#: How many of each field's most frequent (expert, predicted) confusions the summary lists.
TOP_CONFUSIONS = 5


def step_kind(expert: Sequence[SubGoal], index: int) -> str:
    """Which kind of step ``expert[index]`` is: the episode's first Navigate, a later one, an interaction, Stop."""
    action = expert[index].action
    if action == "Stop":
        return "stop"
    if action != "Navigate":
        return "interaction"
    earlier = any(subgoal.action == "Navigate" for subgoal in expert[:index])
    return "later_navigate" if earlier else "first_navigate"


@dataclass
class StepRecord:
    """One scored step: what the planner said and what the expert did."""

    episode: str
    step: int
    task_type: str
    predicted: SubGoal
    expert: SubGoal
    recovery: bool = False
    #: One of STEP_KINDS; left empty, it is worked out from the episode's expert steps at summary time.
    kind: str = ""

    def correct(self) -> tuple[bool, bool, bool]:
        """Whether action, object and receptacle are right."""
        return (self.predicted.action == self.expert.action, self.predicted.object == self.expert.object,
                self.predicted.receptacle == self.expert.receptacle)


class TeacherForcedPlanner(Protocol):
    """Anything that predicts one sub-goal per step of an episode under teacher forcing.

    The prediction for step n may use the true sub-goals before n, never those at or after n.
    """

    def predict_episode(self, episode: Episode) -> list[SubGoal]: ...


def _percent(count: int, total: int) -> float:
    return round(100.0 * count / total, 2) if total else 0.0


def _field_scores(records: Sequence[StepRecord]) -> dict[str, float | int]:
    """Steps, the three field accuracies and total, pooled over ``records``."""
    right = [record.correct() for record in records]
    scores: dict[str, float | int] = {"steps": len(records)}
    for position, name in enumerate(FIELDS):
        scores[name] = _percent(sum(flags[position] for flags in right), len(records))
    scores["total"] = _percent(sum(all(flags) for flags in right), len(records))
    return scores


class Scorer:
    """Collects step records and summarizes them (pooled percentages, breakdowns, a plot)."""

    def __init__(self) -> None:
        self._records: dict[tuple[str, int], StepRecord] = {}

    @property
    def records(self) -> list[StepRecord]:
        """All records, ordered by episode then step, with their step kind filled in."""
        by_episode: dict[str, list[StepRecord]] = defaultdict(list)
        for record in self._records.values():
            by_episode[record.episode].append(record)
        ordered: list[StepRecord] = []
        for episode in sorted(by_episode):
            steps = sorted(by_episode[episode], key=lambda record: record.step)
            expert = [record.expert for record in steps]
            for index, record in enumerate(steps):
                ordered.append(record if record.kind else replace(record, kind=step_kind(expert, index)))
        return ordered

    def add(self, record: StepRecord) -> None:
        """Add one step; a second record for the same ``(episode, step)`` is an error."""
        if record.kind and record.kind not in STEP_KINDS:
            raise InvalidInput(f"step kind must be one of {STEP_KINDS}, got {record.kind!r}")
        key = (record.episode, record.step)
        if key in self._records:
            raise InvalidInput(f"episode {record.episode!r} step {record.step} was scored twice")
        self._records[key] = record

    def add_episode(self, episode_id: str, task_type: str, predicted: Sequence[SubGoal],
                    expert: Sequence[SubGoal], recovery: Sequence[bool] | None = None) -> None:
        """Add every step of one episode; ``predicted`` and ``expert`` pair up by index."""
        if len(predicted) != len(expert):
            raise InvalidInput(f"episode {episode_id!r}: {len(predicted)} predictions for {len(expert)} steps")
        if recovery is not None and len(recovery) != len(expert):
            raise InvalidInput(f"episode {episode_id!r}: {len(recovery)} recovery flags for {len(expert)} steps")
        for index, (guess, truth) in enumerate(zip(predicted, expert, strict=True)):
            self.add(StepRecord(episode_id, index, task_type, guess, truth,
                                recovery=bool(recovery[index]) if recovery is not None else False,
                                kind=step_kind(expert, index)))

    def summary(self, split: str) -> dict:
        """Pooled percentages (2 decimals) and breakdowns per task type and per step kind."""
        records = self.records
        result: dict = {"split": split, **_field_scores(records)}
        episodes = _exact_by_episode(records)
        result["episodes"] = len(episodes)
        result["plan_exact"] = _percent(sum(episodes.values()), len(episodes))
        per_task: dict[str, dict] = {}
        for task_type in sorted({record.task_type for record in records}):
            subset = [record for record in records if record.task_type == task_type]
            exact = _exact_by_episode(subset)
            per_task[task_type] = {**_field_scores(subset), "episodes": len(exact),
                                   "plan_exact": _percent(sum(exact.values()), len(exact))}
        result["per_task_type"] = per_task
        per_kind: dict[str, dict] = {}
        for kind in (*STEP_KINDS, RECOVERY):
            subset = [record for record in records if (record.recovery if kind == RECOVERY else record.kind == kind)]
            wrong = sum(not all(record.correct()) for record in subset)
            per_kind[kind] = {"steps": len(subset), "errors": wrong,
                              "total": _percent(len(subset) - wrong, len(subset))}
        result["per_step_kind"] = per_kind
        result["top_confusions"] = top_confusions(records)
        recovery = [record for record in records if record.recovery]
        if recovery:
            scores = _field_scores(recovery)
            result["recovery_steps"] = scores["steps"]
            for name in (*FIELDS, "total"):
                result[f"recovery_{name}"] = scores[name]
        return result

    def confusion_plot(self, path: str | Path) -> None:
        """Write a PNG: the action confusion matrix and the error counts per step kind."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        records = self.records
        matrix = np.zeros((len(ACTIONS), len(ACTIONS)), dtype=np.int64)
        for record in records:
            matrix[ACTION_INDEX[record.expert.action], ACTION_INDEX[record.predicted.action]] += 1
        figure, (left, right) = plt.subplots(1, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [3, 2]})
        left.imshow(np.log1p(matrix), cmap="Blues")
        for (row, column), count in np.ndenumerate(matrix):
            if count:
                left.text(column, row, str(count), ha="center", va="center", fontsize=7,
                          color="white" if count > matrix.max() / 2 else "black")
        left.set_xticks(range(len(ACTIONS)), ACTIONS, rotation=45, ha="right", fontsize=8)
        left.set_yticks(range(len(ACTIONS)), ACTIONS, fontsize=8)
        left.set_xlabel("predicted action")
        left.set_ylabel("expert action")
        left.set_title(f"action confusion ({len(records)} steps)")
        bottom = np.zeros(len(STEP_KINDS))
        for position, name in enumerate(FIELDS):
            counts = np.array([sum(1 for record in records if record.kind == kind and not record.correct()[position])
                               for kind in STEP_KINDS])
            right.bar(STEP_KINDS, counts, bottom=bottom, label=f"{name} wrong")
            bottom += counts
        right.set_title("errors per step kind (one count per wrong field)")
        right.tick_params(axis="x", labelrotation=20)
        right.legend()
        figure.tight_layout()
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=100)
        plt.close(figure)


def top_confusions(records: Sequence[StepRecord], count: int = TOP_CONFUSIONS) -> dict[str, list[list]]:
    """Per field, the most frequent wrong answers as ``[expert, predicted, steps]``, most frequent first."""
    pairs: dict[str, Counter] = {name: Counter() for name in FIELDS}
    for record in records:
        expert_parts = (record.expert.action, record.expert.object, record.expert.receptacle)
        predicted_parts = (record.predicted.action, record.predicted.object, record.predicted.receptacle)
        for name, right, expert, predicted in zip(FIELDS, record.correct(), expert_parts, predicted_parts,
                                                  strict=True):
            if not right:
                pairs[name][(expert, predicted)] += 1
    return {name: [[expert, predicted, steps] for (expert, predicted), steps in counter.most_common(count)]
            for name, counter in pairs.items()}


def _exact_by_episode(records: Iterable[StepRecord]) -> dict[str, bool]:
    exact: dict[str, bool] = {}
    for record in records:
        exact[record.episode] = exact.get(record.episode, True) and all(record.correct())
    return exact


#: The columns of ``format_table``: (heading, summary key).
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("Actions", "actions"), ("Objects", "objects"), ("Receptacles", "receptacles"), ("Total", "total"),
    ("Plan exact", "plan_exact"))


def format_table(rows: Sequence[tuple[str, dict]], title: str = "Planner",
                 columns: Sequence[tuple[str, str]] = TABLE_COLUMNS) -> str:
    """A text table, one row per ``(name, summary)``: the ``columns`` (Actions, Objects, Receptacles, Total,
    Plan exact unless others are given); numbers with two decimals, counts as they are, missing ones ``-``.

    A ``Recovery Total`` column is added when any summary has recovery steps.
    """
    columns = list(columns)
    if any("recovery_total" in summary for _, summary in rows):
        columns.append(("Recovery Total", "recovery_total"))
    name_width = max([len(title)] + [len(name) for name, _ in rows])
    header = " | ".join([f"{title:<{name_width}}", *(f"{title:>{max(len(title), 6)}}" for title, _ in columns)])
    lines = [header, "-" * len(header)]
    for name, summary in rows:
        cells = []
        for title, key in columns:
            value = summary.get(key)
            text = str(value) if isinstance(value, int) else f"{value:.2f}" if isinstance(value, float) else "-"
            cells.append(f"{text:>{max(len(title), 6)}}")
        lines.append(" | ".join([f"{name:<{name_width}}", *cells]))
    return "\n".join(lines)


def step_kind_table(summary: dict) -> str:
    """A text table of a ``Scorer.summary``'s ``per_step_kind``: steps, errors and Total per step kind."""
    lines = [f"{'step kind':<16} | {'steps':>6} | {'errors':>6} | {'Total':>6}"]
    lines.append("-" * len(lines[0]))
    for kind in (*STEP_KINDS, RECOVERY):
        row = summary["per_step_kind"][kind]
        lines.append(f"{kind:<16} | {row['steps']:>6} | {row['errors']:>6} | {row['total']:>6.2f}")
    return "\n".join(lines)


def evaluate_planner(planner: TeacherForcedPlanner, episodes: Sequence[Episode], progress: bool = True) -> Scorer:
    """Score ``planner`` on every episode (teacher forcing), with a progress bar."""
    scorer = Scorer()
    for episode in tqdm(episodes, desc="evaluate", unit="episode", disable=not progress):
        predicted = planner.predict_episode(episode)
        scorer.add_episode(episode.episode_id, episode.task_type, predicted, episode.subgoals)
    return scorer
