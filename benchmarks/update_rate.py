"""Issue 29 item 2: samples/s of the full row's training update in ``hapfi train``'s own epoch loop, and its ratio
to the FLOP ideal (forward and backward FLOPs by ``torch.utils.flop_counter``, a 2048 matmul timed beside it).

The shipped full row's recipe (models/hapfi-full/README.md, step 5): hapfi-full's weights, frozen cached RGB,
dropout 0.1, 64-step batches, recovery weight 2, float32; ``--overrides`` changes its config (e.g.
'{"attention_dropout": 0.0}'). Episodes: valid_seen, rendered with failures in 80 % and cached as the trainer
does; ``trainer.train_epoch`` over ``trainer.epoch_loader``'s first batches (batch building included). Runs
under any checkout's PYTHONPATH, so that two code versions alternate (round-robin) on the same batches:

    PYTHONPATH=/tmp/hapfi-before .venv/bin/python benchmarks/update_rate.py
    .venv/bin/python benchmarks/update_rate.py --overrides '{"attention_dropout": 0.0}'
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np
import torch
from common import VALID_SEEN_TAR, top_ops
from torch.utils.flop_counter import FlopCounterMode

from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import subgoal_loss
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.training import trainer
from hapfi_ros.training.prediction import StepModel

MATMUL = 2048


def matmul_rate() -> float:
    """FLOP/s of a MATMUL x MATMUL float32 matmul on this process's threads (best of 5)."""
    a, b = torch.randn(MATMUL, MATMUL), torch.randn(MATMUL, MATMUL)
    torch.mm(a, b)
    best = min(timed(lambda: torch.mm(a, b)) for _ in range(5))
    return 2 * MATMUL ** 3 / best


def timed(work) -> float:
    started = time.perf_counter()
    work()
    return time.perf_counter() - started


def measure(overrides: dict, episodes_count: int, batches: int, warmup: int, profile: int = 0) -> dict:
    shipped, tokenizer, _ = load_checkpoint(find_shipped_model("hapfi-full"))
    config = HAPFIConfig.from_dict({**shipped.config.to_dict(), **overrides})
    torch.manual_seed(0)
    model = HAPFI(config, load_pretrained=False)
    model.load_state_dict(shipped.state_dict())
    options = trainer.TrainOptions(alfred_dir=str(VALID_SEEN_TAR), out="/nonexistent", row="full", batch_steps=64,
                                   lr=2e-4, vision_lr=2e-4, failure_rate=0.8, recovery_weight=2.0, epochs=1)
    episodes = load_episodes(VALID_SEEN_TAR, "valid_seen", "location")
    chosen = sorted(np.random.default_rng(0).choice(len(episodes), episodes_count, replace=False))
    source = trainer.SequenceSource([episodes[index] for index in chosen], True, config.image_size, 0.8, model)
    processes = trainer.Processes(0, 1, "cpu", False)
    optimizer = trainer.make_optimizer(options, model, {name for name, _ in model.named_parameters()})
    schedule = trainer.lr_schedule(optimizer, source, options, 0)
    loader = list(itertools.islice(trainer.epoch_loader(source, options, 0, config, tokenizer, processes),
                                   warmup + batches))
    step_model = StepModel(model)
    trainer.train_epoch(step_model, model, optimizer, schedule, loader[:warmup], options, processes, "warm-up")
    flops = update_flops(step_model, loader[warmup][0])
    rate = matmul_rate()
    result = trainer.train_epoch(step_model, model, optimizer, schedule, loader[warmup:], options, processes, "timed")
    after = matmul_rate()
    samples = result["samples_per_s"]
    figures = {"overrides": overrides, "threads": torch.get_num_threads(), "batches": batches,
               "steps": sum(steps for _, steps in loader[warmup:]), "samples_per_s": round(samples, 2),
               "mflop_per_sample": round(flops / 1e6, 1), "matmul_gflop_per_s": round((rate + after) / 2e9, 1),
               "ratio_to_ideal": round((rate + after) / 2 / (samples * flops), 2)}
    if profile:  # the timed batches once more, under the profiler (its time is not in the figures above)
        figures["profile"] = top_ops(lambda: trainer.train_epoch(step_model, model, optimizer, schedule,
                                                                 loader[warmup:], options, processes, "profiled"),
                                     profile)
    return figures


def update_flops(step_model: StepModel, batch) -> float:
    """Forward and backward FLOPs of one update on ``batch``, per sample (no optimizer step)."""
    with FlopCounterMode(display=False) as counter:
        logits = step_model(batch)
        subgoal_loss(logits, batch.targets, batch.steps).backward()
    step_model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / batch.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--overrides", default="{}", help="JSON object of config overrides of the shipped recipe")
    parser.add_argument("--episodes", type=int, default=60, help="valid_seen episodes rendered (default 60)")
    parser.add_argument("--batches", type=int, default=6, help="timed batches of 64 steps (default 6)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed batches first (default 1)")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="also train the timed batches once more under torch.profiler and give its N ops "
                             "with the most self time (default 0: none)")
    arguments = parser.parse_args()
    print(json.dumps(measure(json.loads(arguments.overrides), arguments.episodes, arguments.batches,
                             arguments.warmup, arguments.profile)))


if __name__ == "__main__":
    main()
