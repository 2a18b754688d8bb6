"""The planner step on ONNX Runtime: ``hapfi export`` of the shipped model, the same sub-goals and logits as torch
through ``StreamingPlanner`` (bags, refusals read by a refusal_input model, batches, rollouts), and the refusals
of a missing, stale or unloadable ``model.onnx``. One export (about 15 s) serves every test."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import hapfi_ros
from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import load_checkpoint, save_checkpoint
from hapfi_ros.model.engines import INSTRUCTION_FILE, ONNX_FILE, OnnxRuntimeStep, TorchStep, load_engine
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS
from hapfi_ros.paths import find_shipped_model, find_shipped_path
from hapfi_ros.streaming import PlannerInput, StreamingPlanner, step_together
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.frame_check import checked_model

from .test_model import TEXTS, tiny_model, tiny_tokenizer
from .test_streaming import episode_frames

torch.set_num_threads(1)

MISSING = [name for name in ("onnx", "onnxscript", "onnxruntime") if importlib.util.find_spec(name) is None]
needs_onnx = pytest.mark.skipif(bool(MISSING), reason=f"{', '.join(MISSING)} not installed (requirements.txt)")
#: Float32 rounding between the engines; the bags' sub-goals must be identical.
TOLERANCE = 1e-3


@pytest.fixture(scope="module")
def shipped_export(tmp_path_factory):
    """A copy of the shipped models/hapfi-full, exported with ``hapfi export``."""
    folder = tmp_path_factory.mktemp("hapfi-full")
    for path in find_shipped_model("hapfi-full").iterdir():
        shutil.copy(path, folder)
    assert main(["export", "--checkpoint", str(folder)]) == 0
    return folder


@needs_onnx
def test_the_shipped_model_exported_plans_every_bag_step_as_torch_does(shipped_export):
    model, tokenizer, _ = load_checkpoint(shipped_export)
    planners = {engine: StreamingPlanner(model, tokenizer, engine=engine, checkpoint=shipped_export)
                for engine in ("torch", "onnxruntime")}
    steps = withdrawn = 0
    largest = 0.0
    for bag in find_episode_bags(find_shipped_path("bags")):
        episode = read_episode_bag(bag)
        for planner in planners.values():
            planner.reset(episode.instruction)
        for step in episode.steps:   # teacher forced: the expert's sub-goal is executed after each step
            frame = (step.image, step.detections["detections"], step.detections["width"],
                     step.detections["height"])
            expected, got = (planner.step(*frame) for planner in planners.values())
            assert got.subgoal == expected.subgoal, (bag.name, steps)
            assert got.frame_withdrawn == expected.frame_withdrawn, (bag.name, steps)
            withdrawn += expected.frame_withdrawn
            largest = max(largest, *(float(np.abs(expected.logits[name] - got.logits[name]).max()) for name in HEADS))
            for planner in planners.values():
                planner.executed(step.expert)
            steps += 1
    assert steps > 300 and largest < TOLERANCE
    assert withdrawn < 0.1 * steps  # the shipped frame check withdraws few of the renderer's own frames


@needs_onnx
def test_the_planner_on_onnxruntime_runs_without_torch_as_torch_plans(shipped_export):
    """A process in which torch cannot be imported builds the planner from the exported
    checkpoint (``StreamingPlanner.from_checkpoint``: config, tokenizer, graphs) and walks every bag step, with
    refusals: the sub-goals torch gives here."""
    from . import torch_free_planner

    root = Path(hapfi_ros.__file__).parents[1]
    child = subprocess.run([sys.executable, torch_free_planner.__file__, str(shipped_export)], capture_output=True,
                           text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(root)}, cwd=root)
    assert child.returncode == 0, child.stderr[-3000:]
    result = json.loads(child.stdout.splitlines()[-1])
    assert result["engine"] == "OnnxRuntimeStep"
    assert not [name for name in result["modules"] if name.split(".")[0] in torch_free_planner.BLOCKED]
    assert "hapfi_ros.model.hapfi" not in result["modules"]
    model, tokenizer, _ = load_checkpoint(shipped_export)
    expected = torch_free_planner.walk_bags(StreamingPlanner(model, tokenizer))
    assert len(expected) > 300 and result["subgoals"] == expected


@needs_onnx
def test_a_refusal_input_model_gives_torch_s_logits_on_onnxruntime(shipped_export):
    """Refused sub-goals with their reasons (read after S_<n) and the withdrawn frames: the same logits on both.
    The shipped weights read with refusal_input on: the step's graph is the same (the reasons are sub-goal text)."""
    shipped, tokenizer, _ = load_checkpoint(shipped_export)
    model = HAPFI(dataclasses.replace(shipped.config, refusal_input=True), load_pretrained=False).eval()
    model.load_state_dict(shipped.state_dict())
    planners = [StreamingPlanner(model, tokenizer),
                StreamingPlanner(model, tokenizer, engine=OnnxRuntimeStep(shipped_export, model.config))]
    executed = [SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Apple"), SubGoal("PickupObject", "Mug"),
                SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge"), SubGoal("Stop")]
    refusals = [None, "not_here", "hand_full", None, None, None]
    images, detections = episode_frames(len(executed))
    for planner in planners:
        planner.reset(TEXTS[2])
    for step, (image, frame) in enumerate(zip(images, detections, strict=True)):
        expected, got = (planner.step(image, frame) for planner in planners)
        for name in HEADS:
            assert np.allclose(got.logits[name], expected.logits[name], atol=1e-4), (step, name)
        assert got.frame_withdrawn == expected.frame_withdrawn, step
        for planner in planners:
            planner.executed(executed[step], refusals[step] is None, refusals[step] or "")
        assert planners[1].refusal_notes == planners[0].refusal_notes
    assert planners[0].buffer.subgoals == planners[1].buffer.subgoals


@needs_onnx
def test_batched_steps_on_onnxruntime_match_torch(shipped_export):
    """step_together with one shared engine (as hapfi rollout steps its batch), episodes of unequal lengths."""
    model, tokenizer, _ = load_checkpoint(shipped_export)
    images, detections = episode_frames(3)
    predictions = {}
    for engine in ("torch", load_engine("onnxruntime", model, shipped_export)):
        planners = [StreamingPlanner(model, tokenizer, engine=engine) for _ in range(3)]
        for planner, text in zip(planners, TEXTS, strict=False):
            planner.reset(text)
        planners[1].executed(SubGoal("Navigate", "CounterTop"))
        frames = [PlannerInput(image, frame) for image, frame in zip(images, detections, strict=True)]
        predictions[isinstance(engine, str)] = step_together(planners, frames)
    for expected, got in zip(predictions[True], predictions[False], strict=True):
        assert got.subgoal == expected.subgoal
        assert all(np.allclose(got.logits[name], expected.logits[name], atol=1e-4) for name in HEADS)


@needs_onnx
def test_a_missing_or_stale_model_onnx_is_refused_naming_the_export_command(shipped_export, tmp_path):
    model, tokenizer, _ = load_checkpoint(shipped_export)
    folder = tmp_path / "hapfi-full"
    shutil.copytree(shipped_export, folder)
    (folder / ONNX_FILE).unlink()
    with pytest.raises(InvalidInput, match=f"no .*model.onnx.*hapfi export --checkpoint {folder}"):
        StreamingPlanner(model, tokenizer, engine="onnxruntime", checkpoint=folder)
    shutil.copy(shipped_export / ONNX_FILE, folder)
    (folder / INSTRUCTION_FILE).unlink()
    with pytest.raises(InvalidInput, match=f"no .*instruction.onnx.*hapfi export --checkpoint {folder}"):
        StreamingPlanner(model, tokenizer, engine="onnxruntime", checkpoint=folder)
    shutil.copy(shipped_export / INSTRUCTION_FILE, folder)
    tokenizer = tiny_tokenizer()
    retrained = checked_model(tiny_model("full", tokenizer, freeze_rgb=True))
    save_checkpoint(folder, retrained, tokenizer)
    with pytest.raises(InvalidInput, match=f"other weights.*hapfi export --checkpoint {folder}"):
        StreamingPlanner(retrained, tokenizer, engine="onnxruntime", checkpoint=folder)
    unchecked = tiny_model("full", tokenizer)  # no frame check: the graph's outputs are not its step's
    save_checkpoint(folder, unchecked, tokenizer)
    with pytest.raises(InvalidInput, match=f"gives .*frame_passed.*export it again with `hapfi export --checkpoint "
                                           f"{folder}`"):
        StreamingPlanner(unchecked, tokenizer, engine="onnxruntime", checkpoint=folder)


def test_the_onnxruntime_engine_without_onnxruntime_says_what_to_install(monkeypatch):
    import hapfi_ros.model.engines as engines

    monkeypatch.setattr(engines, "onnxruntime_missing", lambda: True)
    with pytest.raises(InvalidInput, match="needs onnxruntime: pip install -r requirements.txt"):
        engines.load_engine("onnxruntime", tiny_model("lang"), "models/hapfi-lang")
    with pytest.raises(InvalidInput, match="unknown engine 'tensorrt'"):
        engines.load_engine("tensorrt", tiny_model("lang"))


def test_planners_on_different_engines_are_not_stepped_together():
    tokenizer = tiny_tokenizer()
    model = tiny_model("lang", tokenizer)
    planners = [StreamingPlanner(model, tokenizer), StreamingPlanner(model, tokenizer, engine=TorchStep(model))]
    assert planners[0].engine == planners[1].engine    # one model: one torch engine
    for planner in planners:
        planner.reset(TEXTS[0])
    planners[1].engine = lambda inputs: TorchStep(model)(inputs)
    with pytest.raises(InvalidInput, match="share one model and engine"):
        step_together(planners, [PlannerInput(), PlannerInput()])


@needs_onnx
def test_the_planner_node_configured_for_onnxruntime_says_how_to_export(shipped_export, tmp_path):
    from hapfi_ros.nodes.planner_config import StartupError, load_planner

    folder = tmp_path / "hapfi-full"
    shutil.copytree(shipped_export, folder)
    planner, _, _ = load_planner(str(folder), "cpu", 0, 0.0, threads=1, engine="onnxruntime")
    assert isinstance(planner.engine, OnnxRuntimeStep)
    (folder / ONNX_FILE).write_bytes(b"not a graph")
    with pytest.raises(StartupError, match="cannot start engine onnxruntime: ONNX Runtime cannot load"):
        load_planner(str(folder), "cpu", 0, 0.0, threads=1, engine="onnxruntime")
    (folder / ONNX_FILE).unlink()
    with pytest.raises(StartupError, match=f"hapfi export --checkpoint {folder}.*engine:=torch"):
        load_planner(str(folder), "cpu", 0, 0.0, threads=1, engine="onnxruntime")


@needs_onnx
def test_a_rollout_on_onnxruntime_runs_the_episodes_as_on_torch(shipped_export, fixture_episodes, scenes):
    """hapfi rollout --engine: the batch's episodes side by side on one shared session, the same outcomes."""
    from hapfi_ros.closed_loop import make_closed_loop_planner, rollout

    outcomes = [rollout(fixture_episodes[:3], make_closed_loop_planner(str(shipped_export), engine=engine), 0, 0.5,
                        scenes, 300, progress=False) for engine in ("torch", "onnxruntime")]
    assert outcomes[0] == outcomes[1]
