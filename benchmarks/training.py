"""Issue 6 item 5: training samples (steps) per second and peak memory for each preset and Table 1 row.

Each (preset, row) runs in its own process, forked from one fresh process that has loaded the episodes, so its peak
resident memory (VmHWM, counted from the fork) is its own. A process builds the model, tokenizer and
optimizer as ``hapfi train`` does, draws batches of whole episodes (``episode_batches``; the language row
from real ALFRED episodes, the visual rows rendered with failures as the trainer renders them) and times
teacher-forced updates: ``batch_logits`` forward, loss, backward, gradient clipping, AdamW step. Batch
construction (tokenising, rendering) is timed apart: the trainer builds language batches in the training
process and rendered ones in a loader worker.

The language row's epoch over ALFRED train (224,881 steps) is projected from its measured rate.

    .venv/bin/python benchmarks/training.py [--quick]
"""

from __future__ import annotations

import copy
import json
import multiprocessing
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import (
    TRAIN_TAR,
    VALID_SEEN_TAR,
    current_rss_mib,
    describe_machine,
    machine,
    peak_rss_mib,
    results_path,
    save_result,
    standard_arguments,
)

from hapfi_ros.model.config import ROWS

#: (steps per batch, untimed batches, timed batches) per preset; quick runs use the second table.
SIZES = {"small": {"lang": (256, 1, 8), "visual": (64, 1, 3)}, "paper": {"lang": (16, 1, 1), "visual": (4, 0, 1)}}
QUICK_SIZES = {"small": {"lang": (64, 1, 1), "visual": (16, 1, 1)}, "paper": {"lang": (8, 0, 1), "visual": (2, 0, 1)}}
TRAIN_STEPS = 224_881  # steps of ALFRED json_2.1.0 train (counted again when the data is there)


_loaded: tuple | None = None  # (valid_seen episodes, their tokenizer), loaded once and inherited by the forks


def loaded() -> tuple:
    """valid_seen's episodes and a tokenizer trained on their instructions (loaded once a process)."""
    global _loaded
    if _loaded is None:
        from hapfi_ros.alfred.trajectories import load_episodes
        from hapfi_ros.model.tokenizer import train_tokenizer

        episodes = load_episodes(VALID_SEEN_TAR, "valid_seen")
        _loaded = episodes, train_tokenizer(sorted({episode.instruction for episode in episodes}))
    return _loaded


def in_fork(function, *arguments) -> dict:
    """``function(*arguments)`` in a forked child of this process (its peak memory its own, the imports and
    the loaded episodes inherited instead of loaded again)."""
    with multiprocessing.get_context("fork").Pool(1) as pool:
        return pool.apply(function, arguments)


def timed_update(model, optimizer: torch.optim.Optimizer, batch) -> float:
    """Seconds of one teacher-forced update as ``hapfi train`` does it in float32: ``batch_logits`` forward,
    loss, backward, gradient clipping, AdamW step."""
    from hapfi_ros.model.heads import subgoal_loss
    from hapfi_ros.training.prediction import StepModel

    started = time.perf_counter()
    logits = StepModel(model)(batch)
    loss = subgoal_loss({name: value.float() for name, value in logits.items()}, batch.targets, batch.steps)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()
    return time.perf_counter() - started


def measure_one(preset: str, row: str, quick: bool) -> dict:
    """Samples/s and memory of one (preset, row), in this process."""
    from hapfi_ros.model.config import preset_config
    from hapfi_ros.model.hapfi import HAPFI
    from hapfi_ros.training.dataset import StepSequence, episode_batches, make_batch
    from hapfi_ros.training.trainer import SequenceSource

    episodes, tokenizer = loaded()
    config = preset_config(preset, row)
    batch_steps, warmup, timed = (QUICK_SIZES if quick else SIZES)[preset]["lang" if row == "lang" else "visual"]
    config.text_vocab_size = tokenizer.get_vocab_size()
    source = SequenceSource(episodes, config.uses_vision, config.image_size, failure_rate=0.3)
    rng = np.random.default_rng(0)
    groups = list(episode_batches(len(episodes), source.steps, batch_steps, rng))[:warmup + timed]
    batches, build_s, steps = [], 0.0, []
    for group in groups:
        started = time.perf_counter()
        sequences = source.sequences(group, seed=0)
        if len(sequences) == 1 and len(sequences[0].subgoals) > batch_steps:  # paper visual: part of an episode
            sequence = sequences[0]
            sequences = [StepSequence(sequence.episode_id, sequence.task_type, sequence.instruction,
                                      sequence.subgoals[:batch_steps], sequence.recovery[:batch_steps],
                                      sequence.images and sequence.images[:batch_steps],
                                      sequence.detections and sequence.detections[:batch_steps])]
        batches.append(make_batch(sequences, config, tokenizer))
        build_s += time.perf_counter() - started
        steps.append(batches[-1].steps)
    rss_before_model = current_rss_mib()
    torch.manual_seed(0)
    model = HAPFI(config).train()
    optimizer = model.configure_optimizer(5e-4, 0.01)
    update_s = [timed_update(model, optimizer, batch) for batch in batches]
    timed_steps, timed_s = sum(steps[warmup:]), sum(update_s[warmup:])
    return {"preset": preset, "row": row, "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 2),
            "batch_steps": steps[warmup:], "timed_updates": timed, "update_s": [round(s, 3) for s in update_s[warmup:]],
            "samples_per_s": round(timed_steps / timed_s, 2),
            "batch_build_s_per_step": round(build_s / sum(steps), 5),
            "samples_per_s_with_batch_build": round(timed_steps / (timed_s + build_s / sum(steps) * timed_steps), 2),
            "rss_before_model_mib": round(rss_before_model, 1), "peak_rss_mib": round(peak_rss_mib(), 1),
            "peak_training_mib": round(peak_rss_mib() - rss_before_model, 1)}


#: The shipped full row's recipe (models/hapfi-full/README.md, steps 6 to 8: dropout 0.1 but none on the attention
#: probabilities, frozen RGB ViT, float32).
SHIPPED_FULL = {"dropout": 0.1, "attention_dropout": 0.0, "freeze_rgb": True, "fusion_layer_scale": 0.1}
#: The recipes timed against each other: the one before the RGB ViT was frozen, step 5's (dropout 0.1 on the
#: attention probabilities too: SDPA's math path instead of its fused kernel), and the shipped one.
FULL_RECIPES = {"rgb_trained": {}, "attention_dropout": {**SHIPPED_FULL, "attention_dropout": 0.1},
                "shipped": SHIPPED_FULL}


def measure_full_recipes(quick: bool) -> dict:
    """Samples/s of the small full row's update under each of ``FULL_RECIPES`` (float32; a frozen RGB ViT's
    output cached with the box masks once per render, as ``hapfi train`` does), timed round-robin on the same
    episodes; with the FLOPs of the shipped recipe's forward and backward pass (``FlopCounterMode``, on the
    warm-up batch) against a 2048-square matmul timed in each round, its ratio to the FLOP ideal."""
    from flops import PEAK_SIZE, matmul_gflops
    from torch.utils.flop_counter import FlopCounterMode

    from hapfi_ros.model.config import preset_config
    from hapfi_ros.model.hapfi import HAPFI
    from hapfi_ros.training.dataset import cache_frames, episode_batches, make_batch
    from hapfi_ros.training.trainer import SequenceSource

    episodes, tokenizer = loaded()
    source = SequenceSource(episodes, True, 112, failure_rate=0.8)
    rounds = 2 if quick else 6
    groups = list(episode_batches(len(episodes), source.steps, 64, np.random.default_rng(0)))[:rounds + 1]
    rendered = [source.sequences(group, seed=0) for group in groups]
    recipes = {}
    for name, overrides in FULL_RECIPES.items():
        torch.manual_seed(0)
        config = preset_config("small", "full", text_vocab_size=tokenizer.get_vocab_size(), **overrides)
        model = HAPFI(config).train()
        build, cache = [], 0.0
        for sequences in rendered:
            started = time.perf_counter()
            if config.freeze_rgb:
                sequences = [cache_frames(copy.copy(sequence), model) for sequence in sequences]  # frames kept
                cache += time.perf_counter() - started
            build.append(make_batch(sequences, config, tokenizer))
        recipes[name] = {"model": model, "optimizer": model.configure_optimizer(5e-4), "batches": build,
                         "seconds": [], "cache_s": cache}

    shipped = recipes["shipped"]
    with FlopCounterMode(display=False) as counter:
        timed_update(shipped["model"], shipped["optimizer"], shipped["batches"][0])
    flop_per_sample = counter.get_total_flops() / shipped["batches"][0].steps
    matmul = []
    for index in range(rounds + 1):  # round-robin; round 0 is warm-up
        for recipe in recipes.values():
            seconds = timed_update(recipe["model"], recipe["optimizer"], recipe["batches"][index])
            if index:
                recipe["seconds"].append(seconds)
        if index:
            matmul.append(matmul_gflops(PEAK_SIZE, 10))
    steps = sum(batch.steps for batch in recipes["shipped"]["batches"][1:])
    result = {name: {"samples_per_s": round(steps / sum(recipe["seconds"]), 2),
                     "cache_s_per_step": round(recipe["cache_s"] / sum(b.steps for b in recipe["batches"]), 5)}
              for name, recipe in recipes.items()}
    result["shipped_over_attention_dropout"] = round(
        result["shipped"]["samples_per_s"] / result["attention_dropout"]["samples_per_s"], 2)
    matmul_rate = float(np.median(matmul))
    ideal = matmul_rate * 1e9 / flop_per_sample
    result["shipped_flop_ideal"] = {"gflop_per_sample": round(flop_per_sample / 1e9, 3),
                                    "matmul_gflop_s": round(matmul_rate, 1), "ideal_samples_per_s": round(ideal, 1),
                                    "over_ideal": round(ideal / result["shipped"]["samples_per_s"], 2)}
    return result


def measure_rows(quick: bool) -> dict:
    """Every (preset, row) and the full row's recipes, each in a child forked from this process once it has
    loaded the episodes; run in a fresh process, as no torch op may run before the forks (libgomp's threads do
    not survive a fork: a child of a process that has run OpenMP waits for them forever). Progress on stderr."""
    loaded()
    rows = []
    for preset in ("small", "paper"):
        for row in ROWS:
            measured = in_fork(measure_one, preset, row, quick)
            rows.append(measured)
            print(f"  {preset:5s} {row:11s} ({measured['parameters_m']:7.2f} M): {measured['samples_per_s']:9.2f} "
                  f"samples/s ({measured['samples_per_s_with_batch_build']:9.2f} with batch build), peak "
                  f"{measured['peak_rss_mib']:7.0f} MiB RSS ({measured['peak_training_mib']:7.0f} MiB for training)",
                  file=sys.stderr, flush=True)
    recipes = in_fork(measure_full_recipes, quick)
    print(f"  small full row, float32: RGB ViT trained {recipes['rgb_trained']['samples_per_s']:.1f} samples/s; "
          f"with attention dropout (step 5's) {recipes['attention_dropout']['samples_per_s']:.1f}; shipped "
          f"(frozen cached RGB, dropout 0.1, none on attention) {recipes['shipped']['samples_per_s']:.1f} "
          f"({recipes['shipped_over_attention_dropout']:.2f}x step 5's); caching "
          f"{1000 * recipes['shipped']['cache_s_per_step']:.1f} ms per step once per render; shipped "
          f"{recipes['shipped_flop_ideal']['over_ideal']:.2f}x of its FLOP ideal", file=sys.stderr,
          flush=True)
    return {"rows": rows, "full_recipes": recipes}


def train_steps() -> int:
    if not TRAIN_TAR.exists():
        return TRAIN_STEPS
    from hapfi_ros.alfred.trajectories import load_episodes

    return sum(len(episode.steps) for episode in load_episodes(TRAIN_TAR, "train"))


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"training (samples/s, peak memory per preset and row), {describe_machine(info)}", flush=True)
    if not VALID_SEEN_TAR.exists():
        raise FileNotFoundError(f"the training benchmark needs the ALFRED data at {VALID_SEEN_TAR}")
    command = [sys.executable, __file__, "--rows"] + (["--quick"] if quick else [])
    done = subprocess.run(command, stdout=subprocess.PIPE, text=True, timeout=1800)  # its progress on stderr
    if done.returncode != 0:
        raise RuntimeError(f"training benchmark failed ({done.returncode})")
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    rows, recipes = measured["rows"], measured["full_recipes"]
    steps = TRAIN_STEPS if quick else train_steps()
    lang = next(r for r in rows if r["preset"] == "small" and r["row"] == "lang")
    epoch_s = steps / lang["samples_per_s_with_batch_build"]
    result = {"machine": info, "quick": quick, "rows": rows, "alfred_train_steps": steps, "full_recipes": recipes,
              "small_lang_epoch_projected_s": round(epoch_s, 1), "goal_lang_epoch_within_600s": epoch_s <= 600}
    print(f"  one epoch of the small language row over ALFRED train ({steps} steps): {epoch_s:.0f} s projected "
          "(goal <= 600 s)")
    save_result("training", result, out)
    return result


if __name__ == "__main__":
    parser = standard_arguments(__doc__.split("\n\n")[0])
    parser.add_argument("--one", nargs=2, metavar=("PRESET", "ROW"), help="measure one (preset, row), print JSON")
    parser.add_argument("--rows", action="store_true", help="measure every (preset, row) and the recipes, print JSON")
    parser.add_argument("--full-recipes", action="store_true",
                        help="measure the small full row's training recipes against each other, print JSON")
    arguments = parser.parse_args()
    if arguments.full_recipes:
        print(json.dumps(measure_full_recipes(arguments.quick)))
    elif arguments.rows:
        print(json.dumps(measure_rows(arguments.quick)))
    elif arguments.one:
        print(json.dumps(measure_one(*arguments.one, arguments.quick)))
    else:
        run(arguments.quick, arguments.out)
