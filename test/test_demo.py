"""The demo's bundle and what it prints beside its own figures: the bundled bags are the documented sample of
the Table 1 protocol (bags/README.md), bags/protocol.json holds the protocol's figures as the docs give them,
and ``hapfi synth --every`` keeps every K-th episode, each rendered as in the whole set."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hapfi_ros import cli
from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.alfred.trajectories import spread_over_task_types
from hapfi_ros.commands.synth import bag_folder_name
from hapfi_ros.demo import comparison_table, load_protocol

from .conftest import FIXTURE_ALFRED, REPO
from .test_bags import assert_same_episode, write_scene_objects

BAGS = REPO / "bags"
#: The bundle's rule (bags/README.md): every 5th of the protocol's 150 valid_seen episodes, render seed 11.
PROTOCOL_LIMIT, EVERY, SEED = 150, 5, 11


def test_synth_every_keeps_every_kth_episode_rendered_as_in_the_whole_set(tmp_path, capsys):
    args = ["synth", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train", "--size", "32", "--failure-rate",
            "0.5", "--seed", "3", "--scene-objects", str(write_scene_objects(tmp_path)), "--json"]
    assert cli.main([*args, "--out", str(tmp_path / "all")]) == 0
    assert cli.main([*args, "--every", "3", "--out", str(tmp_path / "sample")]) == 0
    whole = {path.name: path for path in find_episode_bags(tmp_path / "all")}
    sample = find_episode_bags(tmp_path / "sample")
    assert 1 < len(sample) < len(whole)
    for path in sample:
        assert_same_episode(read_episode_bag(path), read_episode_bag(whole[path.name]))
    capsys.readouterr()
    assert cli.main([*args, "--every", "0", "--out", str(tmp_path / "none")]) == 2
    assert "--every must be at least 1" in capsys.readouterr().err


def test_the_bundled_bags_are_every_fifth_episode_of_the_protocol(valid_seen_episodes):
    expected = [bag_folder_name(episode.episode_id)
                for episode in spread_over_task_types(valid_seen_episodes, PROTOCOL_LIMIT)[::EVERY]]
    bundled = find_episode_bags(BAGS)
    assert sorted(path.name for path in bundled) == sorted(expected)
    metadata = read_episode_bag(bundled[0]).metadata
    assert (metadata["split"], metadata["seed"], metadata["source"]) == ("valid_seen", SEED, "synthetic")
    assert len({read_episode_bag(path).metadata["task_type"] for path in bundled}) == 7
    assert sum(path.stat().st_size for bag in bundled for path in bag.iterdir()) < 8_000_000


def table_cells(text: str, name: str) -> list[str]:
    """The cells of the first markdown table row of ``text`` whose first cell names `` `name` ``."""
    line = next(line for line in text.splitlines() if line.startswith("|") and f"`{name}`" in line.split("|")[1])
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def test_the_protocol_figures_are_the_docs_own():
    protocol = load_protocol()
    results = (REPO / "docs" / "results.md").read_text()
    table1 = results[results.index("## All four rows of Table 1"):]
    for name, figures in protocol["replay"]["checkpoints"].items():
        total, recovery = table_cells(table1, name)[7:9]
        assert total.split()[0] == f"{figures['total']:.2f}"
        assert recovery.split()[0] == f"{figures['recovery_total']:.2f}"
    closed_loop = (REPO / "docs" / "closed_loop.md").read_text()
    whole = closed_loop[closed_loop.index("planner (all 820 valid_seen annotations)"):]
    for name, figures in protocol["closed_loop"]["checkpoints"].items():
        cells = table_cells(whole.replace("\n  |", "\n|"), name)
        assert cells[4] == f"{figures['success']:.1f}"
        assert cells[5].split(", ")[-1] == f"{figures['episodes_recovered']}/{figures['episodes_with_failures']}"
    assert protocol["closed_loop"]["failure_rate"] == 0.5 and protocol["closed_loop"]["seed"] == 0


@pytest.mark.parametrize("checkpoint", ["hapfi-full", "my-own-model"])
def test_the_comparison_puts_the_protocol_beside_the_demo(checkpoint):
    replay = {"episodes": 30, "steps": 367, "total": 90.19, "recovery_total": 100.0, "recovery_steps": 26}
    closed = {"episodes": 30, "episodes_succeeded": 20, "success_rate": 66.67, "episodes_with_failures": 15,
              "episodes_recovered": 9}
    protocol = load_protocol()
    text = comparison_table(replay, closed, 0.5, 0, protocol, checkpoint)
    assert "90.19" in text and "20 of 30" in text and "9 of 15" in text
    assert "make evaluate" in text and "docs/results.md" in text
    if checkpoint == "hapfi-full":
        replayed = protocol["replay"]["checkpoints"][checkpoint]
        looped = protocol["closed_loop"]["checkpoints"][checkpoint]
        assert f"{replayed['total']:.2f}" in text and f"{looped['success']:.1f} %" in text
        assert f"{looped['episodes_recovered']} of {looped['episodes_with_failures']}" in text
    else:
        assert "no protocol figures for my-own-model" in text
    assert all(len(line) <= 120 for line in text.splitlines()), text


def test_load_protocol_reads_the_shipped_file():
    protocol = load_protocol()
    assert json.loads(Path(protocol["path"]).read_text())["replay"]["rerun"] == "make evaluate"
