"""The planner step on ONNX Runtime: ``hapfi export`` of the shipped model and of a tiny refusal_input model,
the same sub-goals and logits as torch through ``StreamingPlanner``, and the refusals of a missing, stale or
unrunnable ``model.onnx``."""

from __future__ import annotations

import importlib.util
import shutil

import pytest
import torch

from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import load_checkpoint, save_checkpoint
from hapfi_ros.model.engines import ONNX_FILE, OnnxRuntimeStep, TorchStep, load_engine
from hapfi_ros.model.export import export_onnx
from hapfi_ros.model.heads import HEADS
from hapfi_ros.paths import find_shipped_model, find_shipped_path
from hapfi_ros.streaming import PlannerInput, StreamingPlanner, step_together
from hapfi_ros.subgoal import SubGoal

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


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    """A tiny refusal_input full-row checkpoint and its model.onnx."""
    folder = tmp_path_factory.mktemp("tiny")
    tokenizer = tiny_tokenizer()
    save_checkpoint(folder, tiny_model("full", tokenizer, refusal_input=True, history_length=2), tokenizer)
    model, _, _ = load_checkpoint(folder)
    export_onnx(model, folder, folder / ONNX_FILE)
    return folder


@needs_onnx
def test_the_shipped_model_exported_plans_every_bag_step_as_torch_does(shipped_export):
    model, tokenizer, _ = load_checkpoint(shipped_export)
    planners = {engine: StreamingPlanner(model, tokenizer, engine=engine, checkpoint=shipped_export)
                for engine in ("torch", "onnxruntime")}
    steps = 0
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
            largest = max(largest, *(float((expected.logits[name] - got.logits[name]).abs().max()) for name in HEADS))
            for planner in planners.values():
                planner.executed(step.expert)
            steps += 1
    assert steps > 300 and largest < TOLERANCE


@needs_onnx
def test_a_refusal_input_model_gives_torch_s_logits_on_onnxruntime(tiny_export):
    """Refused sub-goals with their reasons (read after S_<n) and the withdrawn frames: the same logits on both."""
    model, tokenizer, _ = load_checkpoint(tiny_export)
    assert model.config.refusal_input
    planners = [StreamingPlanner(model, tokenizer, engine=engine, checkpoint=tiny_export)
                for engine in ("torch", "onnxruntime")]
    executed = [SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Apple"), SubGoal("PickupObject", "Mug"),
                SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge"), SubGoal("Stop")]
    refusals = [None, "not_here", "hand_full", None, None, None]
    images, detections = episode_frames(len(executed))
    for planner in planners:
        planner.reset(TEXTS[2])
    for step, (image, frame) in enumerate(zip(images, detections, strict=True)):
        expected, got = (planner.step(image, frame) for planner in planners)
        for name in HEADS:
            assert torch.allclose(got.logits[name], expected.logits[name], atol=1e-5), (step, name)
        for planner in planners:
            planner.executed(executed[step], refusals[step] is None, refusals[step] or "")
    assert planners[0].buffer.subgoals == planners[1].buffer.subgoals


@needs_onnx
def test_batched_steps_on_onnxruntime_match_torch(tiny_export):
    """step_together with one shared engine (as hapfi rollout steps its batch), episodes of unequal lengths."""
    model, tokenizer, _ = load_checkpoint(tiny_export)
    images, detections = episode_frames(3)
    predictions = {}
    for engine in ("torch", load_engine("onnxruntime", model, tiny_export)):
        planners = [StreamingPlanner(model, tokenizer, engine=engine, checkpoint=tiny_export) for _ in range(3)]
        for planner, text in zip(planners, TEXTS, strict=False):
            planner.reset(text)
        planners[1].executed(SubGoal("Navigate", "CounterTop"))
        frames = [PlannerInput(image, frame) for image, frame in zip(images, detections, strict=True)]
        predictions[isinstance(engine, str)] = step_together(planners, frames)
    for expected, got in zip(predictions[True], predictions[False], strict=True):
        assert got.subgoal == expected.subgoal
        assert all(torch.allclose(got.logits[name], expected.logits[name], atol=1e-5) for name in HEADS)


@needs_onnx
def test_a_missing_or_stale_model_onnx_is_refused_naming_the_export_command(tiny_export, tmp_path):
    model, tokenizer, _ = load_checkpoint(tiny_export)
    shutil.copytree(tiny_export, tmp_path / "tiny")
    folder = tmp_path / "tiny"
    (folder / ONNX_FILE).unlink()
    with pytest.raises(InvalidInput, match=f"no .*model.onnx.*hapfi export --checkpoint {folder}"):
        StreamingPlanner(model, tokenizer, engine="onnxruntime", checkpoint=folder)
    shutil.copy(tiny_export / ONNX_FILE, folder)
    retrained = tiny_model("full", tokenizer, seed=1, refusal_input=True, history_length=2)
    save_checkpoint(folder, retrained, tokenizer)
    with pytest.raises(InvalidInput, match=f"other weights.*hapfi export --checkpoint {folder}"):
        StreamingPlanner(retrained, tokenizer, engine="onnxruntime", checkpoint=folder)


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
    planners[1].engine = lambda inputs: TorchStep(model)(inputs)
    for planner in planners:
        planner.reset(TEXTS[0])
    with pytest.raises(InvalidInput, match="share one model and engine"):
        step_together(planners, [PlannerInput(), PlannerInput()])


@needs_onnx
def test_the_planner_node_configured_for_onnxruntime_says_how_to_export(tiny_export, tmp_path):
    from hapfi_ros.nodes.planner_config import StartupError, load_planner

    shutil.copytree(tiny_export, tmp_path / "tiny")
    planner, _, _ = load_planner(str(tmp_path / "tiny"), "cpu", 0, 0.0, threads=1, engine="onnxruntime")
    assert isinstance(planner.engine, OnnxRuntimeStep)
    (tmp_path / "tiny" / ONNX_FILE).write_bytes(b"not a graph")
    with pytest.raises(StartupError, match="cannot start engine onnxruntime: ONNX Runtime cannot load"):
        load_planner(str(tmp_path / "tiny"), "cpu", 0, 0.0, threads=1, engine="onnxruntime")
    (tmp_path / "tiny" / ONNX_FILE).unlink()
    with pytest.raises(StartupError, match=f"hapfi export --checkpoint {tmp_path / 'tiny'}.*engine:=torch"):
        load_planner(str(tmp_path / "tiny"), "cpu", 0, 0.0, threads=1, engine="onnxruntime")
