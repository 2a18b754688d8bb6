"""The planner on ONNX Runtime in a process where torch cannot be imported (``test_engines``).

Run as a script with an exported checkpoint folder: ``import torch`` fails, the
planner is built by ``StreamingPlanner.from_checkpoint(..., engine="onnxruntime")`` and walks the bundled bags
(``walk_bags``); prints one JSON object: the sub-goals and the modules the process loaded. The test's own
process imports ``walk_bags`` to walk the same steps on torch.
"""

from __future__ import annotations

import json
import sys

#: Modules the torch-free planner must not need.
BLOCKED: tuple[str, ...] = ("torch",)
#: Every REFUSE_EVERY-th step's sub-goal is reported refused ("not_here"), so that the refused sub-goals are
#: avoided (``heads.decode_avoiding``) and their frames withdrawn; the others execute the expert's sub-goal.
REFUSE_EVERY = 5


def walk_bags(planner) -> list[str]:
    """The planner's sub-goal at every step of the bundled bags (teacher forced, with refusals)."""
    from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
    from hapfi_ros.paths import find_shipped_path

    subgoals = []
    for bag in find_episode_bags(find_shipped_path("bags")):
        episode = read_episode_bag(bag)
        planner.reset(episode.instruction)
        for number, step in enumerate(episode.steps):
            detections = step.detections
            prediction = planner.step(step.image, detections["detections"], detections["width"], detections["height"])
            subgoals.append(str(prediction.subgoal))
            refused = number % REFUSE_EVERY == REFUSE_EVERY - 1
            planner.executed(prediction.subgoal if refused else step.expert, not refused, "not_here")
    return subgoals


if __name__ == "__main__":
    for name in BLOCKED:
        sys.modules[name] = None  # import torch: ImportError
    from hapfi_ros.streaming import StreamingPlanner

    planner = StreamingPlanner.from_checkpoint(sys.argv[1], engine="onnxruntime", threads=1)
    subgoals = walk_bags(planner)
    print(json.dumps({"subgoals": subgoals, "engine": type(planner.engine).__name__,
                      "modules": sorted(name for name, module in sys.modules.items() if module is not None)}))
