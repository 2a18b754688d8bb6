"""Template planners: FILM's seven sub-goal templates, fed predicted or ground-truth task arguments.

``film`` predicts the task type and arguments from the instruction alone (the shipped
instruction classifier, trained on ALFRED train by ``hapfi train-baseline``); ``oracle-template``
feeds the templates ALFRED's own ``pddl_params``, the ceiling of any template planner.

The templates are FILM's as FILM wrote them (``Obj`` = object target, ``+Sliced`` after a sliced
task's prefix ``Pickup Knife, Slice Obj, Put SinkBasin``; the slice itself names the whole object,
as FILM and ALFRED do). Where the data disagrees (DeskLamp as often as FloorLamp, ButterKnife
about as often as Knife, no navigation before the re-pickup in heat/cool/clean, the knife put
down elsewhere than the sink) the templates are kept, and those steps count as errors.

FILM has no Navigate steps: ``Navigate <target>`` is inserted before each interaction whose
target (a Put's receptacle, else its object) is not where the last navigation went. That is
the ``object`` navigation convention; under ``location`` a template planner cannot know where
things lie, so its Navigate steps mostly miss.

Two ways to score a template planner under teacher forcing (``ALIGNMENTS``):

- ``history`` (the default, and how HAPFI is scored): at step n the planner is given the true
  history S_<n, finds its place in its template (``template_position``) and predicts the next
  sub-goal by FILM's Navigate rule (``next_after_history``). One deviation of the data from the
  template costs that step only.
- ``index``: the prediction for step n is the n-th sub-goal of its plan, Stop past the end; the
  history is ignored, so one deviation shifts every later step.
"""

from __future__ import annotations

from pathlib import Path

from hapfi_ros.alfred.goals import TaskArguments
from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.errors import InvalidInput
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import EMPTY, OBJECT_INDEX

#: FILM's names for the receptacle part of sinks and bathtubs.
BASIN = {"Sink": "SinkBasin", "Bathtub": "BathtubBasin"}
#: Receptacles that FILM opens before a Put and closes after it.
OPEN_TO_PUT = ("Fridge", "Cabinet", "Microwave", "Drawer", "Safe")
TEMPLATE_PLANNERS = ("film", "oracle-template")
ALIGNMENTS = ("history", "index")
#: History alignment: how many template steps ahead an interaction of the history is looked for. Chosen on
#: ALFRED train (every 10th annotation, oracle template, ``object``: Total 82.07 with 1 or 2, 80.87 with 3,
#: 78.26 unbounded), never on valid_seen.
LOOKAHEAD = 2
SHIPPED_CLASSIFIER = "film-classifier"


def add_target(receptacle: str, held: str) -> list[SubGoal]:
    """FILM's ``add_target``: Open, Put, Close for an openable receptacle, else just Put."""
    receptacle = BASIN.get(receptacle, receptacle)
    put = SubGoal("PutObject", held, receptacle)
    if receptacle in OPEN_TO_PUT:
        return [SubGoal("OpenObject", receptacle), put, SubGoal("CloseObject", receptacle)]
    return [put]


def film_interactions(arguments: TaskArguments) -> list[SubGoal]:
    """The interaction sub-goals of FILM's template for ``arguments`` (no Navigate, no Stop)."""
    target = arguments.object_target
    steps: list[SubGoal] = []
    if arguments.sliced:
        steps += [SubGoal("PickupObject", "Knife"), SubGoal("SliceObject", target),
                  SubGoal("PutObject", "Knife", "SinkBasin")]
        target = f"{target}Sliced"
    pickup = SubGoal("PickupObject", target)
    task = arguments.task_type
    if task == "pick_and_place_simple":
        steps += [pickup, *add_target(arguments.parent_target, target)]
    elif task == "pick_two_obj_and_place":
        steps += [pickup, *add_target(arguments.parent_target, target)] * 2
    elif task == "pick_and_place_with_movable_recep":
        mrecep = arguments.mrecep_target
        steps += [pickup, *add_target(mrecep, target), SubGoal("PickupObject", mrecep),
                  *add_target(arguments.parent_target, mrecep)]
    elif task == "pick_clean_then_place_in_recep":
        steps += [pickup, SubGoal("PutObject", target, "SinkBasin"), SubGoal("ToggleObjectOn", "Faucet"),
                  SubGoal("ToggleObjectOff", "Faucet"), pickup, *add_target(arguments.parent_target, target)]
    elif task == "pick_heat_then_place_in_recep":
        steps += [pickup, SubGoal("OpenObject", "Microwave"), SubGoal("PutObject", target, "Microwave"),
                  SubGoal("CloseObject", "Microwave"), SubGoal("ToggleObjectOn", "Microwave"),
                  SubGoal("ToggleObjectOff", "Microwave"), SubGoal("OpenObject", "Microwave"), pickup,
                  SubGoal("CloseObject", "Microwave"), *add_target(arguments.parent_target, target)]
    elif task == "pick_cool_then_place_in_recep":
        steps += [pickup, SubGoal("OpenObject", "Fridge"), SubGoal("PutObject", target, "Fridge"),
                  SubGoal("CloseObject", "Fridge"), SubGoal("OpenObject", "Fridge"), pickup,
                  SubGoal("CloseObject", "Fridge"), *add_target(arguments.parent_target, target)]
    else:  # look_at_obj_in_light
        steps += [pickup, SubGoal("ToggleObjectOn", "FloorLamp")]
    return steps


def interaction_target(subgoal: SubGoal) -> str:
    """Where an interaction happens: a Put's receptacle, else its object."""
    return subgoal.receptacle if subgoal.action == "PutObject" else subgoal.object


def insert_navigation(interactions: list[SubGoal]) -> list[SubGoal]:
    """Put ``Navigate <target>`` before each interaction whose target is not the last destination."""
    plan: list[SubGoal] = []
    destination = None
    for subgoal in interactions:
        target = interaction_target(subgoal)
        if target != destination:
            plan.append(SubGoal("Navigate", target))
            destination = target
        plan.append(subgoal)
    return plan


def template_plan(arguments: TaskArguments) -> list[SubGoal]:
    """The whole plan of a template planner: navigation inserted, ending with Stop."""
    return [*insert_navigation(film_interactions(arguments)), SubGoal("Stop")]


def align_by_index(plan: list[SubGoal], steps: int) -> list[SubGoal]:
    """One prediction per step: the n-th sub-goal of the plan, Stop past its end."""
    return [plan[index] if index < len(plan) else SubGoal("Stop") for index in range(steps)]


def template_position(interactions: list[SubGoal], history: list[SubGoal]) -> int:
    """How many of the template's ``interactions`` the ``history`` has done.

    Each interaction of the history advances the position past the first template step within
    ``LOOKAHEAD`` steps of it that equals it (the data skipped the steps between, e.g. an Open of a
    receptacle already open); one not found there counts as the template's next step where the action is
    the same (the data's argument differs, e.g. ButterKnife for Knife), else the template lacks it and it is
    skipped. The window keeps an interaction the template does later (an Open before the pickup) from
    jumping the position past everything between.
    """
    position = 0
    for done in history:
        if done.action in ("Navigate", "Stop"):
            continue
        window = range(position, min(position + LOOKAHEAD, len(interactions)))
        match = next((index for index in window if interactions[index] == done), None)
        if match is not None:
            position = match + 1
        elif position < len(interactions) and interactions[position].action == done.action:
            position += 1
    return position


def next_after_history(interactions: list[SubGoal], history: list[SubGoal]) -> SubGoal:
    """A template planner's next sub-goal given the true history.

    The template's next interaction, after ``Navigate <its target>`` where the agent is elsewhere
    (FILM's rule): the agent is at its last Navigate's destination and at the target of every
    interaction since. Right after a Navigate, the interaction itself (under ``location`` the Navigate
    names a place, not the object). Stop once the template is done.
    """
    position = template_position(interactions, history)
    if position == len(interactions):
        return SubGoal("Stop")
    upcoming = interactions[position]
    target = interaction_target(upcoming)
    if not history:
        return SubGoal("Navigate", target)
    if history[-1].action == "Navigate":
        return upcoming
    here: set[str] = set()
    for done in reversed(history):
        if done.action == "Navigate":
            here.add(done.object)
            break
        here.add(interaction_target(done))
    return upcoming if target in here else SubGoal("Navigate", target)


def align_with_history(interactions: list[SubGoal], truth: list[SubGoal]) -> list[SubGoal]:
    """One prediction per step, each from the true history before it (teacher forcing)."""
    return [next_after_history(interactions, truth[:index]) for index in range(len(truth))]


class OracleTemplatePlanner:
    """FILM's templates fed ALFRED's ground-truth task type and arguments."""

    name = "oracle-template"

    def __init__(self, alignment: str = ALIGNMENTS[0]) -> None:
        if alignment not in ALIGNMENTS:
            raise InvalidInput(f"unknown alignment {alignment!r}; expected one of {ALIGNMENTS}")
        self.alignment = alignment

    def arguments(self, episode: Episode) -> TaskArguments:
        return TaskArguments.from_pddl_params(episode.task_type, episode.pddl_params)

    def predict_episode(self, episode: Episode) -> list[SubGoal]:
        arguments = self.arguments(episode)
        if self.alignment == "index":
            return align_by_index(template_plan(arguments), len(episode.steps))
        return align_with_history(film_interactions(arguments), episode.subgoals)


class FilmPlanner(OracleTemplatePlanner):
    """FILM-style: the instruction classifier predicts task type and arguments, the templates plan."""

    name = "film"

    def __init__(self, classifier_folder: str | Path | None = None, alignment: str = ALIGNMENTS[0]) -> None:
        super().__init__(alignment)
        from hapfi_ros.paths import find_shipped_model
        from hapfi_ros.training.instruction_classifier import InstructionClassifier

        folder = Path(classifier_folder) if classifier_folder else find_shipped_model(SHIPPED_CLASSIFIER)
        self.classifier_folder = folder
        self.classifier = InstructionClassifier.load(self.classifier_folder)

    def arguments(self, episode: Episode) -> TaskArguments:
        return decode_arguments(self.classifier.predict([episode.instruction])[0])


def decode_arguments(probabilities: dict[str, dict[str, float]]) -> TaskArguments:
    """Task arguments from the classifier's per-field label probabilities.

    The task type is the most likely one; the arguments it needs are the most likely
    non-empty labels (a parent for all but look_at_obj_in_light, a movable receptacle for
    pick_and_place_with_movable_recep), the others ``empty``. Sliced only where the object
    has sliced pieces.
    """

    def best(field: str, allow_empty: bool = False) -> str:
        choices = {label: p for label, p in probabilities[field].items() if allow_empty or label != EMPTY}
        return max(choices, key=choices.__getitem__) if choices else EMPTY

    task_type = best("task_type")
    object_target = best("object_target")
    parent = best("parent_target") if task_type != "look_at_obj_in_light" else EMPTY
    mrecep = best("mrecep_target") if task_type == "pick_and_place_with_movable_recep" else EMPTY
    sliced = probabilities["object_sliced"].get("true", 0.0) > 0.5 and f"{object_target}Sliced" in OBJECT_INDEX
    return TaskArguments(task_type, object_target, parent, mrecep, sliced)


def make_template_planner(name: str, classifier_folder: str | Path | None = None,
                          alignment: str = ALIGNMENTS[0]) -> OracleTemplatePlanner:
    """The planner called ``name`` (one of TEMPLATE_PLANNERS), scored with ``alignment`` (one of ALIGNMENTS)."""
    if name == "film":
        return FilmPlanner(classifier_folder, alignment)
    if name == "oracle-template":
        return OracleTemplatePlanner(alignment)
    raise InvalidInput(f"unknown planner {name!r}; expected one of {TEMPLATE_PLANNERS}")
