"""Shipped names resolve by path or by name, from any folder; a name not found lists what is shipped, once."""

from __future__ import annotations

import pytest

from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model, find_shipped_path, share_candidates, shipped_name

EPISODE = "trial_T20190907_054906_608944_0"


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """The current folder is a fresh one outside the checkout."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize(("spec", "name"), [("bags/x", "x"), ("x", "x"), ("bags/x/", "x"), ("bags", ""),
                                            ("bags/", ""), ("", "")])
def test_shipped_name_drops_the_kind_folder(spec, name):
    assert shipped_name("bags", spec) == name


def test_models_resolve_by_name_with_or_without_their_folder(elsewhere):
    full = find_shipped_model("hapfi-full")
    assert full.is_dir() and (full / "config.json").is_file() and full.name == DEFAULT_MODEL
    assert find_shipped_model("models/hapfi-full") == full
    assert find_shipped_model("") == full
    assert find_shipped_model("models/hapfi-rgb-history").name == "hapfi-rgb-history"


def test_bags_resolve_by_name_by_folder_and_as_a_whole(elsewhere):
    bags = find_shipped_path("bags", "bags/")
    assert bags.is_dir() and bags.name == "bags"
    assert find_shipped_path("bags", "bags") == bags == find_shipped_path("bags")
    assert find_shipped_path("bags", f"bags/{EPISODE}") == bags / EPISODE == find_shipped_path("bags", EPISODE)
    assert (find_shipped_path("config", "planner.yaml")).is_file()


def test_an_existing_path_wins_over_a_shipped_name(elsewhere):
    own = elsewhere / "models" / "hapfi-full"
    own.mkdir(parents=True)
    assert find_shipped_model("models/hapfi-full").resolve() == own
    assert find_shipped_model(str(own)) == own


def test_a_name_not_found_lists_what_is_shipped_once(elsewhere):
    with pytest.raises(FileNotFoundError) as error:
        find_shipped_model("no-such-model")
    message = str(error.value)
    assert "'no-such-model' is neither a path nor a shipped name under models/" in message
    assert "hapfi-full" in message and "film-classifier" in message
    assert message.count("/models") == 1, message
    with pytest.raises(FileNotFoundError, match="shipped in .*bags: trial_"):
        find_shipped_path("bags", "bags/trial_nothing")


def test_share_candidates_are_each_listed_once():
    candidates = share_candidates()
    assert len(candidates) == len(set(candidates))
