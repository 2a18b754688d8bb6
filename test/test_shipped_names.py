"""The ``hapfi`` command run from a folder outside the checkout with shipped names only: ``--bags bags``,
``--bags bags/<episode>``, ``--checkpoint hapfi-lang``, and the shipped planner when no --checkpoint or
--planner is given; a name not found is one line that lists what is shipped. (The same through the ROS 2
command line and launch, from a colcon install: test_ros_cli.py.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .conftest import FIXTURE_ALFRED

HAPFI = Path(sys.prefix) / "bin" / "hapfi"
#: A short bundled episode (7 steps).
EPISODE = "trial_T20190907_054906_608944_0"


def hapfi(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(HAPFI), *args], cwd=cwd, capture_output=True, text=True, timeout=600)


def last_json(result: subprocess.CompletedProcess) -> dict:
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.splitlines()[-1])


def test_evaluate_scores_the_bundled_bags_with_the_shipped_planner(tmp_path):
    summary = last_json(hapfi(tmp_path, "evaluate", "--bags", "bags", "--limit", "1", "--json"))
    assert summary["checkpoint"] == "hapfi-full" and summary["row"] == "full" and summary["episodes"] == 1


def test_evaluate_takes_a_checkpoint_and_an_episode_by_name(tmp_path):
    summary = last_json(hapfi(tmp_path, "evaluate", "--checkpoint", "hapfi-lang-synth", "--bags", f"bags/{EPISODE}",
                              "--json"))
    assert summary["checkpoint"] == "hapfi-lang-synth" and summary["episodes"] == 1 and summary["steps"] == 7


def test_rollout_runs_the_shipped_planner(tmp_path):
    summary = last_json(hapfi(tmp_path, "rollout", "--alfred-dir", str(FIXTURE_ALFRED), "--limit", "1", "--json"))
    assert summary["checkpoint"] == "hapfi-full" and summary["episodes"] == 1


def test_a_checkpoint_name_not_found_is_one_line_listing_the_shipped_ones(tmp_path):
    result = hapfi(tmp_path, "evaluate", "--checkpoint", "no-such-model", "--bags", "bags")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hapfi evaluate: error: 'no-such-model' is neither a path nor a "
                                                   "shipped name under models/"), result.stderr
    assert "hapfi-full" in lines[0] and lines[0].count("/models") == 1
