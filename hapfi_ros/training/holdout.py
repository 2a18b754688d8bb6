"""The train hold-out: which ALFRED train trajectories ``hapfi train`` keeps for selection (light: no torch, so
that the command-line parsers can show its default)."""

from __future__ import annotations

import zlib

#: Share of ALFRED train trajectories that ``hapfi train`` holds out for selection by default.
HOLDOUT_FRACTION = 0.05


def in_holdout(episode_id: str, fraction: float = HOLDOUT_FRACTION) -> bool:
    """Whether an episode's trajectory belongs to the train hold-out (stable across runs and machines)."""
    trial = episode_id.rsplit(":", 1)[0]
    return zlib.crc32(trial.encode()) % 10_000 < fraction * 10_000
