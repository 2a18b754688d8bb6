"""Online equals offline: the planner over DDS predicts what `hapfi evaluate` predicts on the bundled bags.

The shipped default checkpoint (models/hapfi-full) drives a planner process; the player replays every
bundled episode bag and records the plans. Each recorded sub-goal must equal the batched teacher-forced
prediction for the same step (same argmax on every head, softmax scores allclose), and `hapfi score` on
the recording must give the same table as `hapfi evaluate --bags`.
"""

from __future__ import annotations

import json
import signal
import subprocess

import torch

from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.model.heads import decode
from hapfi_ros.paths import find_shipped_model, find_shipped_path
from hapfi_ros.topics import SUBGOAL
from hapfi_ros.training.dataset import from_synthetic, make_batch
from hapfi_ros.training.prediction import TeacherForcedCheckpoint, batch_logits

from .test_nodes import DOMAINS, HAPFI, PLANNER, PLAYER, read_bag, ros_env, wait_for_text

SCORED = ("steps", "episodes", "actions", "objects", "receptacles", "total", "plan_exact",
          "recovery_steps", "recovery_total", "per_step_kind", "per_task_type")


def offline_predictions(checkpoint, bags) -> dict[tuple[str, int], tuple[dict, dict]]:
    """(episode, step) -> (predicted sub-goal dict, softmax score of each argmax) from the batched forward."""
    planner = TeacherForcedCheckpoint(str(checkpoint))
    result = {}
    for bag in bags:
        sequence = from_synthetic(read_episode_bag(bag))
        batch = make_batch([sequence], planner.config, planner.tokenizer)
        with torch.no_grad():
            logits = batch_logits(planner.model, batch)
        scores = {name: torch.softmax(value, -1).max(-1).values.tolist() for name, value in logits.items()}
        for step, subgoal in enumerate(decode(logits)):
            result[(sequence.episode_id, step)] = (subgoal.to_dict(), {k: v[step] for k, v in scores.items()})
    return result


def test_planner_over_dds_predicts_what_evaluate_predicts(tmp_path) -> None:
    checkpoint, bags_folder = find_shipped_model("hapfi-full"), find_shipped_path("bags")
    bags = find_episode_bags(bags_folder)
    env = ros_env(tmp_path, next(DOMAINS))
    log = tmp_path / "planner.log"
    with log.open("w") as out:
        planner = subprocess.Popen([str(PLANNER)], env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for_text(log, "waiting for an instruction", 60, planner)
        record = tmp_path / "plans"
        player = subprocess.run([str(PLAYER), "--episode", str(bags_folder), "--record", str(record),
                                 "--timeout", "30"], env=env, capture_output=True, text=True, timeout=300)
        assert player.returncode == 0, player.stderr[-3000:]
    finally:
        planner.send_signal(signal.SIGINT)
        planner.wait(timeout=15)
    online = {}
    for topic, _, text in read_bag(record):
        if topic == SUBGOAL:
            plan = json.loads(text)
            online[(plan["episode"], plan["step"])] = plan
    offline = offline_predictions(checkpoint, bags)
    assert online.keys() == offline.keys()
    for key, (subgoal, scores) in offline.items():
        plan = online[key]
        assert {name: plan[name] for name in subgoal} == subgoal, key
        for name, value in scores.items():
            assert abs(plan["scores"][name] - value) < 1e-3, (key, name, plan["scores"][name], value)

    def last_json(command: list[str]) -> dict:
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]
        return json.loads(result.stdout.strip().splitlines()[-1])

    scored = last_json([str(HAPFI), "score", str(record), "--json"])
    evaluated = last_json([str(HAPFI), "evaluate", "--checkpoint", str(checkpoint), "--bags", str(bags_folder),
                           "--json"])
    assert {key: scored[key] for key in SCORED} == {key: evaluated[key] for key in SCORED}
