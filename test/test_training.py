"""Training: checkpoint, log and plot written; deterministic; resume; torchrun DDP equals one process."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from hapfi_ros.alfred.bags import find_episode_bags
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.heads import subgoal_loss
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.dataset import episode_batches, history_strings
from hapfi_ros.training.holdout import in_holdout
from hapfi_ros.training.trainer import TrainOptions, train

from .conftest import FIXTURE_ALFRED

TINY = json.dumps({"text_width": 32, "text_layers": 1, "text_heads": 2, "text_mlp": 64, "head_hidden": 32,
                   "max_instruction_tokens": 16, "max_subgoal_tokens": 32, "dropout": 0.0})


def options(out, **changes) -> TrainOptions:
    base = dict(alfred_dir=str(FIXTURE_ALFRED), out=str(out), row="lang", epochs=1, batch_steps=24,
                holdout_fraction=0.3, overrides=TINY, progress=False, seed=3)
    return TrainOptions(**{**base, **changes})


def weights(folder) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "model.safetensors"))


def assert_same_weights(a, b, **tolerance) -> None:
    first, second = weights(a), weights(b)
    assert first.keys() == second.keys()
    for name in first:
        assert torch.allclose(first[name], second[name], **tolerance), name


def test_refused_sub_goals_join_no_history_and_are_read_with_their_reasons_where_the_row_reads_them() -> None:
    executed = [SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Knife"), SubGoal("SliceObject", "Apple"),
                SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge"), SubGoal("Stop")]
    refusals = [None, "not_here", "no_knife", None, None, None]
    assert history_strings(executed, refusals=refusals) == [
        "", "Navigate CounterTop", "Navigate CounterTop", "Navigate CounterTop", "Navigate CounterTop Navigate Fridge",
        "Navigate CounterTop Navigate Fridge OpenObject Fridge"]
    both = "refused PickupObject Knife not here refused SliceObject Apple no knife"
    assert history_strings(executed, refusals=refusals, read_refusals=True) == [
        "", "Navigate CounterTop", "Navigate CounterTop refused PickupObject Knife not here",
        f"Navigate CounterTop {both}",
        f"Navigate CounterTop Navigate Fridge {both}",  # a Navigate carried out keeps them
        "Navigate CounterTop Navigate Fridge OpenObject Fridge"]  # an interaction carried out clears them
    words = history_strings(executed, True, refusals, True)
    assert words[2] == "navigate counter top refused pickup object knife not here"


def test_history_strings_hold_only_the_past() -> None:
    subgoals = [SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge"), SubGoal("Stop")]
    assert history_strings(subgoals) == ["", "Navigate Fridge", "Navigate Fridge OpenObject Fridge"]


def test_holdout_is_by_trajectory_and_stable() -> None:
    assert in_holdout("trial_T0000_000001:0", 0.3) == in_holdout("trial_T0000_000001:1", 0.3)
    assert not in_holdout("trial_T0000_000002:0", 0.3)


def test_episode_batches_cover_every_episode_once() -> None:
    import numpy as np
    steps = [5, 9, 3, 12, 7, 4]
    batches = list(episode_batches(len(steps), steps, 10, np.random.default_rng(0)))
    assert sorted(i for batch in batches for i in batch) == list(range(len(steps)))
    assert all(sum(steps[i] for i in batch[:-1]) < 10 for batch in batches)


def test_train_writes_checkpoint_log_and_plot_and_is_deterministic(tmp_path) -> None:
    result = train(options(tmp_path / "a", epochs=2))
    for name in ("model.safetensors", "config.json", "tokenizer.json", "vocab.json", "train_log.jsonl",
                 "training.png"):
        assert (tmp_path / "a" / name).exists(), name
    assert not (tmp_path / "a.resume").exists()
    log = [json.loads(line) for line in (tmp_path / "a" / "train_log.jsonl").read_text().splitlines()]
    assert [row["epoch"] for row in log] == [1, 2]
    assert log[0]["holdout"]["steps"] > 0 and 0 <= result["best_holdout_selection"] <= 150
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["row"] == "lang" and config["navigate_target"] == "location"
    train(options(tmp_path / "b", epochs=2, save_epochs=True))
    assert_same_weights(tmp_path / "a", tmp_path / "b", atol=0, rtol=0)
    kept = json.loads((tmp_path / "b" / "config.json").read_text())["metadata"]["training"]["epoch"]
    for epoch in (1, 2):  # every epoch's checkpoint beside the kept one, loadable, the kept one among them
        folder = tmp_path / "b.epochs" / f"epoch-{epoch}"
        assert json.loads((folder / "config.json").read_text())["metadata"]["training"]["epoch"] == epoch
    assert_same_weights(tmp_path / "b", tmp_path / "b.epochs" / f"epoch-{kept}", atol=0, rtol=0)


def test_resume_after_an_interruption_gives_the_uninterrupted_result(tmp_path, monkeypatch) -> None:
    from hapfi_ros.training import trainer
    train(options(tmp_path / "straight", epochs=2))

    def interrupt(*_args) -> None:
        raise KeyboardInterrupt
    monkeypatch.setattr(trainer, "plot_log", interrupt)  # called after the epoch's state is saved
    with pytest.raises(KeyboardInterrupt):
        train(options(tmp_path / "resumed", epochs=2))
    assert (tmp_path / "resumed.resume" / "state.json").exists()
    monkeypatch.undo()
    train(options(tmp_path / "resumed", epochs=2, resume=True))
    assert not (tmp_path / "resumed.resume").exists()
    log = [json.loads(line) for line in (tmp_path / "resumed" / "train_log.jsonl").read_text().splitlines()]
    assert [row["epoch"] for row in log] == [1, 2]
    assert_same_weights(tmp_path / "straight", tmp_path / "resumed", atol=1e-6, rtol=1e-5)


def test_train_cli_reports_bad_row_cleanly(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["train", "--alfred-dir", str(FIXTURE_ALFRED), "--out", "x", "--row", "nothing"])


def test_torchrun_two_processes_equal_one_process_with_the_same_global_batch(tmp_path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    common = ["--alfred-dir", str(FIXTURE_ALFRED), "--row", "lang", "--epochs", "1", "--batch-size", "24",
              "--holdout", "0.3", "--overrides", TINY, "--seed", "3", "--no-progress"]
    one = subprocess.run([sys.executable, "-m", "hapfi_ros.cli", "train", "--out", str(tmp_path / "one"), *common],
                         env=env, capture_output=True, text=True, timeout=240)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                          "--master-port", "29533", "-m", "hapfi_ros.cli", "train", "--out", str(tmp_path / "two"),
                          *common], env=env, capture_output=True, text=True, timeout=240)
    assert two.returncode == 0, two.stderr[-3000:]
    assert "2 process(es)" in two.stdout
    assert_same_weights(tmp_path / "one", tmp_path / "two", atol=1e-5, rtol=1e-4)


VISUAL_TINY = json.dumps({"image_size": 28, "patch_size": 2, "vision_width": 16, "rgb_layers": 1, "rgb_heads": 2,
                          "rgb_mlp": 32, "box_layers": 1, "box_heads": 2, "box_mlp": 32, "stage2_layers": 1,
                          "stage2_heads": 2, "stage2_mlp": 32, "fusion_width": 16, "fusion_heads": 2,
                          **json.loads(TINY)})


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_evaluate_scores_a_checkpoint_on_json_and_on_bags(tmp_path, capsys) -> None:
    train(options(tmp_path / "lang"))
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(tmp_path / "lang"), "--alfred-dir", str(FIXTURE_ALFRED),
                 "--split", "valid_seen", "--json"]) == 0
    result = last_json(capsys)
    assert (result["steps"], result["episodes"], result["row"]) == (10, 2, "lang")
    assert {"actions", "objects", "receptacles", "total", "plan_exact", "split"} <= set(result)
    assert main(["evaluate", "--checkpoint", str(tmp_path / "lang"), "--bags", "bags", "--limit", "3", "--json"]) == 0
    assert last_json(capsys)["episodes"] == 3


def test_visual_rows_train_on_rendered_episodes_and_need_frames_to_evaluate(tmp_path, capsys) -> None:
    train(options(tmp_path / "full", row="full", overrides=VISUAL_TINY, failure_rate=1.0))
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(tmp_path / "full"), "--alfred-dir", str(FIXTURE_ALFRED)]) == 2
    assert "needs camera frames" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(tmp_path / "full"), "--bags", "bags", "--json"]) == 0
    result = last_json(capsys)
    assert result["episodes"] == len(find_episode_bags(Path("bags")))
    assert result["recovery_steps"] > 0 and "recovery_total" in result
    assert result["per_step_kind"]["recovery"]["steps"] == result["recovery_steps"]
    assert main(["evaluate", "--checkpoint", str(tmp_path / "full"), "--bags", "bags", "--json",
                 "--ablate", "frames"]) == 0
    ablated = last_json(capsys)
    assert ablated["ablate"] == "frames" and ablated["steps"] == result["steps"]
    assert main(["evaluate", "--planner", "film", "--alfred-dir", str(FIXTURE_ALFRED), "--ablate", "frames"]) == 2


def test_average_renders_the_hold_out_in_the_scene_style_it_is_given(tmp_path, capsys) -> None:
    def selection(*style: str) -> str:
        assert main(["average", "hapfi-full", "hapfi-full", "--out", str(tmp_path / "soup"), "--alfred-dir",
                     str(FIXTURE_ALFRED), "--holdout", "0.3", "--selection-camera", "none", *style]) == 0
        scores = [line for line in capsys.readouterr().out.splitlines() if "hold-out total" in line]
        return scores[0].split(": ", 1)[1]

    plain = selection()
    assert selection("--scene-style", "plain") == plain  # the default, as hapfi train's
    assert selection("--scene-style", "randomised") != plain  # randomised scenes: other frames, other scores


def test_the_frames_ablations_give_each_episode_the_next_ones_frames_or_images_alone() -> None:
    from hapfi_ros.commands.evaluate import swap_frames
    from hapfi_ros.subgoal import SubGoal
    from hapfi_ros.training.dataset import StepSequence

    def sequence(name: str, steps: int) -> StepSequence:
        return StepSequence(name, "t", name, [SubGoal("Stop")] * steps, images=[f"{name}{k}" for k in range(steps)],
                            detections=[{"n": f"{name}{k}"} for k in range(steps)])

    a, b = swap_frames([sequence("a", 3), sequence("b", 2)])
    assert (a.episode_id, a.images, a.detections[2]) == ("a", ["b0", "b1", "b1"], {"n": "b1"})
    assert (b.episode_id, b.images) == ("b", ["a0", "a1"])
    a, b = swap_frames([sequence("a", 3), sequence("b", 2)], "images")
    assert (a.images, a.detections) == (["b0", "b1", "b1"], [{"n": "a0"}, {"n": "a1"}, {"n": "a2"}])
    assert (b.images, b.detections) == (["a0", "a1"], [{"n": "b0"}, {"n": "b1"}])


def test_a_visual_row_started_from_the_language_row_keeps_its_text_side_and_trains_its_vision(tmp_path) -> None:
    from hapfi_ros.model.checkpoint import load_checkpoint
    from hapfi_ros.model.config import HAPFIConfig
    from hapfi_ros.model.hapfi import HAPFI
    from hapfi_ros.training.trainer import warm_start

    train(options(tmp_path / "lang", epochs=1))
    source, tokenizer, _ = load_checkpoint(tmp_path / "lang")
    config = dict(source.config.to_dict(), **json.loads(VISUAL_TINY), row="full", fusion_layer_scale=0.1)
    model = HAPFI(HAPFIConfig.from_dict(config))
    copied = warm_start(model, source)
    assert any(name.startswith("text.") for name in copied) and "heads.action.net.0.weight" in copied
    head, source_head = model.heads["action"].net[0].weight, source.heads["action"].net[0].weight
    width = model.config.vision_width
    assert torch.equal(head[:, width:], source_head) and head[:, :width].abs().sum() > 0
    ids, mask = torch.tensor([[2, 5, 6, 3]]), torch.tensor([[True] * 4])
    frames = torch.randn(1, model.config.num_patches, width, requires_grad=True)
    logits = model(ids, mask, ids, mask, current=frames, history=frames.detach(), history_count=torch.tensor([1]))
    loss = subgoal_loss(logits, torch.tensor([[1, 1, 1]]))
    loss.backward()
    # The vision side gets gradient from the first update (zero vision columns would pass none back).
    assert frames.grad.abs().sum() > 0 and model.boxes is not None


def test_cached_frames_give_the_logits_of_rendering_and_encoding_them(tmp_path) -> None:
    from hapfi_ros.alfred.synth import render_episode
    from hapfi_ros.alfred.trajectories import load_episodes
    from hapfi_ros.training.dataset import cache_frames, from_synthetic, make_batch
    from hapfi_ros.training.prediction import batch_logits

    from .test_model import tiny_model, tiny_tokenizer

    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer, freeze_rgb=True)
    episodes = load_episodes(FIXTURE_ALFRED, "train")[:3]
    fresh = [from_synthetic(render_episode(episode, seed=index, size=48, failure_rate=0.5))
             for index, episode in enumerate(episodes)]
    cached = [cache_frames(from_synthetic(render_episode(episode, seed=index, size=48, failure_rate=0.5)), model)
              for index, episode in enumerate(episodes)]
    assert cached[0].images is None and cached[0].rgb_embedding.dtype == torch.float16
    with torch.no_grad():
        expected = batch_logits(model, make_batch(fresh, model.config, tokenizer))
        got = batch_logits(model, make_batch(cached, model.config, tokenizer))
    for name in expected:
        torch.testing.assert_close(got[name], expected[name], atol=2e-2, rtol=1e-2)  # float16 cache
    model.train()
    assert not model.rgb.training and not any(p.requires_grad for p in model.rgb.parameters())
    unfrozen = tiny_model("full", tokenizer)
    with pytest.raises(ValueError, match="frozen"):
        cache_frames(fresh[0], unfrozen)


def test_a_frame_store_on_disk_keeps_exactly_the_cached_inputs_and_leaves_no_file(tmp_path) -> None:
    from hapfi_ros.alfred.trajectories import load_episodes
    from hapfi_ros.training.dataset import FrameStore, make_batch
    from hapfi_ros.training.trainer import SequenceSource

    from .test_model import tiny_model, tiny_tokenizer

    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer, freeze_rgb=True)
    episodes = load_episodes(FIXTURE_ALFRED, "train")
    in_memory = SequenceSource(episodes, True, 48, 0.5, cache_model=model, cache_seed=1)
    store = FrameStore(tmp_path / "frames", segment_steps=8)  # several segments, an episode may outgrow one
    on_disk = SequenceSource(episodes, True, 48, 0.5, cache_model=model, cache_seed=1, store=store)
    assert store.segments > 2 and not any((tmp_path / "frames").iterdir())
    for kept, stored in zip(in_memory.cached, on_disk.cached, strict=True):
        assert torch.equal(kept.rgb_embedding, stored.rgb_embedding) and torch.equal(kept.box_masks, stored.box_masks)
    indices = list(range(len(episodes)))
    expected = make_batch(in_memory.sequences(indices, 0), model.config, tokenizer)
    got = make_batch(on_disk.sequences(indices, 0), model.config, tokenizer)
    assert torch.equal(got.rgb_embedding, expected.rgb_embedding) and torch.equal(got.boxes, expected.boxes)
    (tmp_path / "a-file").write_text("")
    with pytest.raises(InvalidInput, match="cannot keep the frame cache in"):
        FrameStore(tmp_path / "a-file" / "frames")


def test_selection_weighs_recovery_where_the_holdout_has_recovery_steps() -> None:
    from hapfi_ros.training.trainer import selection_score

    assert selection_score({"total": 72.0}) == 72.0
    never_recovers = selection_score({"total": 72.5, "recovery_steps": 40, "recovery_total": 0.0})
    recovers = selection_score({"total": 71.0, "recovery_steps": 40, "recovery_total": 60.0})
    assert recovers > never_recovers


def test_optimizer_groups_give_each_parameter_its_learning_rate() -> None:
    from .test_model import tiny_model

    model = tiny_model("full")
    optimizer = model.configure_optimizer(1e-4, lr_of=lambda name: 1e-4 if name.startswith("text.") else 1e-3)
    names = {id(parameter): name for name, parameter in model.named_parameters()}
    for group in optimizer.param_groups:
        for parameter in group["params"]:
            assert group["lr"] == (1e-4 if names[id(parameter)].startswith("text.") else 1e-3)
            assert group["weight_decay"] == (0.01 if parameter.dim() >= 2 else 0.0)
    assert sum(len(group["params"]) for group in optimizer.param_groups) == len(names)


def test_recovery_weight_scales_the_loss_of_recovery_steps() -> None:
    logits = {name: torch.randn(4, 9) for name in ("action", "object", "receptacle")}
    targets = torch.randint(0, 9, (4, 3))
    plain = subgoal_loss(logits, targets, 4.0)
    assert torch.allclose(subgoal_loss(logits, targets, 4.0, torch.ones(4)), plain)
    weights = torch.tensor([1.0, 3.0, 1.0, 1.0])
    single = subgoal_loss({k: v[1:2] for k, v in logits.items()}, targets[1:2], 4.0)
    assert torch.allclose(subgoal_loss(logits, targets, 4.0, weights), plain + 2 * single)


def test_init_from_keeps_the_source_tokenizer(tmp_path) -> None:
    train(options(tmp_path / "lang", epochs=1))
    train(options(tmp_path / "full", row="full", overrides=VISUAL_TINY, init_from=str(tmp_path / "lang")))
    assert (tmp_path / "lang" / "tokenizer.json").read_text() == (tmp_path / "full" / "tokenizer.json").read_text()


def test_init_from_spells_the_history_as_the_source_learned_it(tmp_path) -> None:
    words = json.dumps({**json.loads(TINY), "subgoal_words": True})
    train(options(tmp_path / "lang", overrides=words))
    train(options(tmp_path / "full", row="full", overrides=VISUAL_TINY, init_from=str(tmp_path / "lang")))
    assert json.loads((tmp_path / "full" / "config.json").read_text())["subgoal_words"] is True


@pytest.mark.parametrize("row", ["lang", "current", "rgb-history", "full"])
def test_batch_logits_in_chunks_of_similar_length_equal_one_padded_chunk(row) -> None:
    """Chunking the steps by text length (each chunk trimmed to its own longest) changes no logit."""
    from hapfi_ros.alfred.synth import render_episode
    from hapfi_ros.alfred.trajectories import load_episodes
    from hapfi_ros.training.dataset import from_synthetic, make_batch
    from hapfi_ros.training.prediction import batch_logits

    from .test_model import tiny_model, tiny_tokenizer

    tokenizer = tiny_tokenizer()
    model = tiny_model(row, tokenizer)
    episodes = load_episodes(FIXTURE_ALFRED, "train")[::-1][:6]  # text lengths out of order across episodes
    sequences = [from_synthetic(render_episode(episode, seed=index, size=48, failure_rate=0.5))
                 for index, episode in enumerate(episodes)]
    batch = make_batch(sequences, model.config, tokenizer)
    assert batch.steps > 50
    steps = batch.episode_of_step
    with torch.no_grad():  # the reference: one forward over all steps, padded to the batch's longest
        current = history = counts = None
        if model.config.uses_vision:
            current = model.encode_frames(batch.rgb, batch.boxes)
            if model.config.uses_visual_history:
                pairs = [model.history_means(chunk, model.config.history_length)
                         for chunk in current.split(batch.steps_per_episode)]
                history, counts = torch.cat([m for m, _ in pairs]), torch.cat([c for _, c in pairs])
        instruction = model.encode_instruction(batch.instruction_ids, batch.instruction_mask)[steps]
        whole = model(None, batch.instruction_mask[steps], batch.subgoal_ids, batch.subgoal_mask, current,
                      history, counts, instruction_embedding=instruction)
        chunked = batch_logits(model, batch, chunk_steps=3)
    for name, logits in whole.items():
        assert logits.std(0).mean() > 1e-4  # steps differ, so a step answered with another's logits shows
        torch.testing.assert_close(chunked[name], logits, atol=1e-6, rtol=1e-5)


def test_a_run_that_does_not_beat_the_checkpoint_in_its_folder_leaves_it_and_its_log(tmp_path, capsys) -> None:
    out = tmp_path / "lang"
    train(options(out, epochs=2, lr=2e-3))
    before = {name: (out / name).read_bytes() for name in ("model.safetensors", "config.json", "train_log.jsonl")}
    train(options(out, epochs=1, lr=1e-9, seed=4))  # an untrained model: worse on the same hold-out
    assert "scores" in capsys.readouterr().out
    assert {name: (out / name).read_bytes() for name in before} == before
    log = [json.loads(line) for line in (out / "train_log.not_kept.jsonl").read_text().splitlines()]
    assert len(log) == 1 and (out / "training.not_kept.png").is_file()
    assert json.loads((out / "config.json").read_text())["metadata"]["training"]["replaced"] is None


@pytest.mark.parametrize("native", [True, False])
def test_bf16_is_used_only_where_the_cpu_has_it(native, tmp_path, capsys, monkeypatch) -> None:
    from hapfi_ros.model.checkpoint import load_checkpoint
    from hapfi_ros.training import trainer

    assert trainer.native_bf16("cuda:0")
    monkeypatch.setattr(trainer, "native_bf16", lambda device: native)
    train(options(tmp_path / "run", bf16=True))
    assert ("--bf16 ignored" in capsys.readouterr().err) == (not native)
    assert load_checkpoint(tmp_path / "run")[2]["training"]["bf16"] == native


def test_average_of_checkpoints_is_the_mean_of_their_weights(tmp_path, capsys) -> None:
    first = train(options(tmp_path / "a", seed=3))
    train(options(tmp_path / "b", seed=3, epochs=2))
    capsys.readouterr()
    assert main(["average", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "soup"),
                 "--weights", "0.25", "0.75", "--alfred-dir", str(FIXTURE_ALFRED), "--holdout", "0.3"]) == 0
    a, b, soup = weights(tmp_path / "a"), weights(tmp_path / "b"), weights(tmp_path / "soup")
    for name in soup:
        if soup[name].is_floating_point():
            assert torch.allclose(soup[name], 0.25 * a[name] + 0.75 * b[name], atol=1e-6), name
    scores = [line for line in capsys.readouterr().out.splitlines() if "hold-out total" in line]
    assert len(scores) == 3  # the average, then each input, on the run's hold-out
    assert scores[1].endswith(f"selection {first['best_holdout_selection']:.2f}")  # as hapfi train scored it
    narrower = json.dumps({**json.loads(TINY), "head_hidden": 16})
    train(options(tmp_path / "other", overrides=narrower))  # another config: not one model
    assert main(["average", str(tmp_path / "a"), str(tmp_path / "other"), "--out", str(tmp_path / "bad")]) == 2
