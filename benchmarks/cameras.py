"""Issue 27's "Must show" table for any set of checkpoints: the protocol bags seen through each camera, and closed
loop with and without the held-out cameras.

Usage (from the repository root; the full protocol, for the session that retrains the rows):
    python benchmarks/cameras.py --checkpoints hapfi-full hapfi-lang-synth hapfi-boxes
Small sample (what this script was checked with):
    python benchmarks/cameras.py --checkpoints hapfi-full hapfi-lang-synth --episodes 10 --seeds 11 \\
        --cameras identity heldout-sensor --rollout-episodes 10 --rollout-failure-rates 0.5 \\
        --rollout-cameras identity heldout-sensor

Teacher forcing: the protocol bags (valid_seen, ``--episodes`` 150, failure rate 0.5, seeds 11 to 13, 300 px:
the folders of ``make evaluate``, ``.cache/protocol-r<version>/seed<N>``, rendered here where missing; other
sizes in ``.cache/cameras-r<version>/``) scored by ``hapfi evaluate --bags FOLDER --camera NAME --json`` for each
camera of ``CAMERAS``: ``swap`` is ``--ablate frames`` (each bag's frames from the next bag, detections too),
``swap-images`` ``--ablate images`` (the next bag's images, the bag's own detections: issue 27's "images
unrelated to the scene"),
``mild-light``, ``noise`` and ``blank`` are this module's ``module:function`` cameras. Closed loop: ``hapfi rollout
--split valid_seen --limit N --failure-rate R --seed 0 --camera NAME --json``. Both run in this process through
the command line's own ``main``, so every figure is what the command prints. Total and recovery Total are
the mean over the seeds. Results: one JSON per run under ``--out`` (default ``.cache/results/cameras``) and the
tables on standard output; the goals of the issue are checked where ``--full`` and ``--language`` are among
the checkpoints. Nothing here asserts a goal.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import shutil
import statistics
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # so that ``benchmarks.cameras:...`` resolves as a ``--camera``
    sys.path.insert(0, str(REPO))

from hapfi_ros.cameras import PhotometricCamera  # noqa: E402
from hapfi_ros.cli import main as hapfi  # noqa: E402

VALID_SEEN_TAR = REPO.parent / "shared" / "data" / "alfred" / "alfred-json_2.1.0-valid_seen.tar.xz"
RENDER_VERSION = int(re.search(r"^RENDER_VERSION = (\d+)", (REPO / "hapfi_ros/alfred/render.py").read_text(),
                               re.MULTILINE).group(1))


def mild_light(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A mild light change (issue 27's second row): brighter, lower contrast, slight sensor noise; its
    parameters drawn from the episode's stream at each frame, so they vary a little from frame to frame."""
    return PhotometricCamera(brightness=float(rng.uniform(10.0, 25.0)), contrast=float(rng.uniform(0.85, 0.95)),
                             noise_sigma=float(rng.uniform(1.0, 3.0)))(image, rng)


def noise(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Images unrelated to the scene: uniform noise of the frame's size."""
    return rng.integers(0, 256, image.shape, dtype=np.uint8)


def blank(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """No image: a black frame, what frame dropout's ``blank`` mode trains a visual row on (its fallback)."""
    return np.zeros_like(image)


#: Camera name in the table -> (``--camera`` value, extra ``hapfi evaluate`` arguments).
CAMERAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "identity": ("identity", ()),
    "mild-light": ("benchmarks.cameras:mild_light", ()),
    "randomised": ("randomised", ()),
    "heldout-lens": ("heldout-lens", ()),
    "heldout-sensor": ("heldout-sensor", ()),
    "swap": ("identity", ("--ablate", "frames")),
    "swap-images": ("identity", ("--ablate", "images")),
    "noise": ("benchmarks.cameras:noise", ()),
    "blank": ("benchmarks.cameras:blank", ()),
    "monochrome": ("monochrome", ()),
}
ROLLOUT_CAMERAS = ("identity", "heldout-lens", "heldout-sensor")


def run_json(arguments: list[str]) -> dict:
    """``hapfi ARGUMENTS --json`` in this process: the JSON object it prints last (its text on failure)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = hapfi([*arguments, "--json"])
    if code != 0:
        raise SystemExit(f"hapfi {' '.join(arguments)} failed ({code}):\n{out.getvalue()[-2000:]}")
    return json.loads(out.getvalue().strip().splitlines()[-1])


def protocol_bags(alfred: Path, episodes: int, seed: int) -> Path:
    """The protocol bags of one seed, rendered where missing (as ``make evaluate`` renders them)."""
    folder = (REPO / ".cache" / f"protocol-r{RENDER_VERSION}" / f"seed{seed}" if episodes == 150 else
              REPO / ".cache" / f"cameras-r{RENDER_VERSION}" / f"seed{seed}-{episodes}")
    if not folder.is_dir():
        partial = folder.with_name(folder.name + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        print(f"rendering {episodes} valid_seen episodes, seed {seed}, into {folder}", flush=True)
        run_json(["synth", "--alfred-dir", str(alfred), "--split", "valid_seen", "--out", str(partial),
                  "--limit", str(episodes), "--failure-rate", "0.5", "--seed", str(seed)])
        partial.rename(folder)
    return folder


def mean(values: list[float]) -> float:
    return round(statistics.mean(values), 2)


def teacher_forced(checkpoints: list[str], cameras: list[str], bags: list[Path], out: Path) -> dict:
    """{checkpoint: {camera: {total, recovery_total, per_seed}}}, each run's JSON written under ``out``."""
    table: dict[str, dict[str, dict]] = {}
    for checkpoint in checkpoints:
        for camera in cameras:
            spec, extra = CAMERAS[camera]
            runs = []
            for folder in bags:
                result = run_json(["evaluate", "--checkpoint", checkpoint, "--bags", str(folder), "--camera", spec,
                                   *extra])
                (out / f"{Path(checkpoint).name}-{camera}-{folder.name}.json").write_text(json.dumps(result))
                runs.append(result)
            table.setdefault(checkpoint, {})[camera] = {
                "total": mean([run["total"] for run in runs]),
                "recovery_total": mean([run.get("recovery_total", 0.0) for run in runs]),
                "per_seed": [run["total"] for run in runs], "steps": sum(run["steps"] for run in runs)}
            print(f"{checkpoint} through {camera}: Total {table[checkpoint][camera]['total']:.2f}, recovery "
                  f"{table[checkpoint][camera]['recovery_total']:.2f} (seeds {table[checkpoint][camera]['per_seed']})",
                  flush=True)
    return table


def closed_loop(checkpoints: list[str], cameras: list[str], rates: list[float], episodes: int, alfred: Path,
                out: Path) -> dict:
    """{checkpoint: {camera: {rate: success %}}} of ``hapfi rollout --camera``, each run's JSON under ``out``."""
    table: dict[str, dict[str, dict[str, float]]] = {}
    for checkpoint in checkpoints:
        for camera in cameras:
            for rate in rates:
                result = run_json(["rollout", "--checkpoint", checkpoint, "--alfred-dir", str(alfred), "--split",
                                   "valid_seen", "--limit", str(episodes), "--failure-rate", str(rate), "--seed", "0",
                                   "--camera", CAMERAS[camera][0]])
                (out / f"{Path(checkpoint).name}-rollout-{camera}-{rate}.json").write_text(json.dumps(result))
                table.setdefault(checkpoint, {}).setdefault(camera, {})[str(rate)] = result["success_rate"]
                print(f"{checkpoint} closed loop through {camera}, failure rate {rate}: success "
                      f"{result['success_rate']:.2f} % of {result['episodes']}", flush=True)
    return table


def markdown(teacher: dict, loop: dict, checkpoints: list[str], cameras: list[str], rates: list[float]) -> str:
    names = [f"`{Path(checkpoint).name}`" for checkpoint in checkpoints]
    lines = ["| frames | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for camera in cameras:
        cells = [f"{teacher[c][camera]['total']:.2f} ({teacher[c][camera]['recovery_total']:.1f})" for c in checkpoints]
        lines.append(f"| {camera} | " + " | ".join(cells) + " |")
    lines.append("\nTeacher forcing: Total (recovery-step Total), mean over the seeds.")
    if loop:
        loop_cameras = list(next(iter(loop.values())))
        lines += ["", "| closed loop, success % | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
        for camera in loop_cameras:
            for rate in rates:
                cells = [f"{loop[c][camera][str(rate)]:.2f}" for c in checkpoints]
                lines.append(f"| {camera}, failure rate {rate} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def goals(teacher: dict, loop: dict, full: str, language: str) -> list[str]:
    """Issue 27's goals, as facts (met or not) for the rows present."""
    if full not in teacher or language not in teacher:
        return []
    rows = teacher[full]
    lines = []
    for camera, scores in rows.items():
        lead = scores["total"] - teacher[language][camera]["total"]
        lines.append(f"{camera}: {full} leads {language} by {lead:+.2f} (goal +3): {'met' if lead >= 3 else 'NOT met'}")
    if "identity" in rows:
        own = rows["identity"]
        lead = own["total"] - teacher[language]["identity"]["total"]
        met = lead >= 6 and own["recovery_total"] >= 90
        lines.append(f"own frames: lead {lead:+.2f} (goal +6), recovery {own['recovery_total']:.2f} (goal 90): "
                     f"{'met' if met else 'NOT met'}")
        if "mild-light" in rows:
            share = 100 * rows["mild-light"]["total"] / own["total"]
            lines.append(f"mild light: {share:.2f} % of own frames' Total (goal 98): "
                         f"{'met' if share >= 98 else 'NOT met'}")
    if full in loop and "identity" in loop[full]:
        for camera, by_rate in loop[full].items():
            for rate, success in by_rate.items():
                gap = success - loop[full]["identity"][rate]
                if camera != "identity":
                    lines.append(f"closed loop {camera}, failure rate {rate}: {gap:+.2f} points from own frames "
                                 f"(goal within 3): {'met' if abs(gap) <= 3 else 'NOT met'}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", nargs="+", default=["hapfi-full", "hapfi-lang-synth"],
                        help="checkpoint folders or shipped names (default hapfi-full hapfi-lang-synth)")
    parser.add_argument("--cameras", nargs="+", choices=list(CAMERAS), default=list(CAMERAS),
                        help="cameras of the teacher-forced table (default all)")
    parser.add_argument("--episodes", type=int, default=150, help="protocol bags per seed (default 150)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13], help="render seeds (default 11 12 13)")
    parser.add_argument("--rollout-episodes", type=int, default=200,
                        help="valid_seen episodes closed loop (default 200; 0: no closed loop)")
    parser.add_argument("--rollout-failure-rates", type=float, nargs="+", default=[0.0, 0.5],
                        help="closed-loop failure rates (default 0 0.5)")
    parser.add_argument("--rollout-cameras", nargs="+", choices=list(CAMERAS), default=list(ROLLOUT_CAMERAS),
                        help=f"closed-loop cameras (default {' '.join(ROLLOUT_CAMERAS)}; swap and swap-images are "
                             "teacher forcing only)")
    parser.add_argument("--alfred-valid-seen", type=Path, default=VALID_SEEN_TAR, help="valid_seen json or .tar.xz")
    parser.add_argument("--full", default="hapfi-full", help="the row the goals are about (default hapfi-full)")
    parser.add_argument("--language", default="hapfi-lang-synth",
                        help="the language-only row it must lead (default hapfi-lang-synth)")
    parser.add_argument("--out", type=Path, default=REPO / ".cache" / "results" / "cameras",
                        help="folder for each run's JSON and the summary (default .cache/results/cameras)")
    args = parser.parse_args()
    ablations = [name for name in args.rollout_cameras if CAMERAS[name][1]]  # rows made by hapfi evaluate's options
    if ablations:
        parser.error(f"{' and '.join(ablations)} (another episode's frames) only exist in teacher forcing: a camera "
                     "sees one episode")
    args.out.mkdir(parents=True, exist_ok=True)
    bags = [protocol_bags(args.alfred_valid_seen, args.episodes, seed) for seed in args.seeds]
    teacher = teacher_forced(args.checkpoints, args.cameras, bags, args.out)
    loop = (closed_loop(args.checkpoints, args.rollout_cameras, args.rollout_failure_rates, args.rollout_episodes,
                        args.alfred_valid_seen, args.out) if args.rollout_episodes else {})
    report = markdown(teacher, loop, args.checkpoints, args.cameras, args.rollout_failure_rates)
    checks = goals(teacher, loop, args.full, args.language)
    print("\n" + report + ("\n\n" + "\n".join(checks) if checks else ""))
    summary = {"episodes": args.episodes, "seeds": args.seeds, "rollout_episodes": args.rollout_episodes,
               "teacher_forced": teacher, "closed_loop": loop, "goals": checks}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    (args.out / "summary.md").write_text(report + "\n\n" + "\n".join(checks) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
