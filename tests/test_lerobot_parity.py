"""recipes/lerobot_parity.py: the paired comparison of its two arms, and the recipe as a script
on a tiny Meta-World run (``slow``)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from _recipes import ROOT, run_script
from conftest import import_recipe

parity = import_recipe("lerobot_parity")


def _results(outcomes: dict[str, list[bool]], seeds: dict[str, list[int]] | None = None) -> dict:
    """A run's results with the same outcomes in both settings."""
    per_task = {t: {"seeds": (seeds or {}).get(t, list(range(len(o)))), "successes": o,
                    "success_rate": sum(o) / len(o)} for t, o in outcomes.items()}
    return {"episodes": {"refine": per_task, "no_refine": per_task}}


def test_compare_is_lerobot_minus_original_pooled_over_tasks():
    original = _results({"a": [True] * 10, "b": [True] * 10})
    lerobot = _results({"a": [True] * 10, "b": [False] * 5 + [True] * 5})
    c = parity.compare(original, lerobot, "no_refine", tolerance=0.1)
    assert c["overall"]["n"] == 20
    assert c["overall"]["difference"] == pytest.approx(-0.25)
    assert c["overall"]["discordant"] == [0, 5]  # [lerobot only, original only]
    assert c["per_task"]["a"]["difference"] == 0.0
    assert c["per_task"]["b"]["difference"] == pytest.approx(-0.5)
    assert c["overall"]["parity"] is False  # |-0.25| >= 0.1


def test_compare_calls_equal_outcomes_parity():
    same = _results({"a": [True, False] * 10})
    assert parity.compare(same, same, "refine", tolerance=0.1)["overall"]["parity"] is True


def test_compare_refuses_different_episode_seeds_and_names_the_task():
    original = _results({"a": [True] * 4, "b": [True] * 4})
    lerobot = _results({"a": [True] * 4, "b": [True] * 4}, seeds={"b": [9, 8, 7, 6]})
    with pytest.raises(ValueError, match="'b'.*different episode seeds"):
        parity.compare(original, lerobot, "refine", tolerance=0.1)


@pytest.mark.slow  # the recipe as a script: collection, export, two trainings and evaluations
def test_lerobot_parity_recipe_runs_both_arms_and_reuses_them(tmp_path: Path):
    overrides = ",".join(f'"{o}"' for o in [
        "env.tasks=[reach-v3]", f"dataset.dir={tmp_path / 'demos'}", "dataset.demos_per_task=2",
        "dataset.num_envs=1", "env.image_size=32", "model.preset=tiny", "train.steps=3",
        "train.batch_size=4", "train.log_every=1", "optim.warmup_steps=1", "logger.backend=",
        "eval.episodes_per_task=2", "eval.max_steps=10", "eval.num_envs=2"])
    args = [f"train_overrides=[{overrides}]", "num_threads=1", f"work_dir={tmp_path / 'work'}",
            f"results_dir={tmp_path / 'results'}"]
    run_script(ROOT / "recipes" / "lerobot_parity.py", args)
    first = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert (tmp_path / "work" / "export" / "meta" / "info.json").is_file()
    assert first["arms"]["lerobot"]["config"]["dataset"]["source"] == "lerobot"
    assert first["arms"]["original"]["config"]["dataset"]["source"] == "scripted"
    for setting in ("refine", "no_refine"):
        assert first["comparisons"][setting]["overall"]["n"] == 2
    assert {p.name for p in (tmp_path / "results").iterdir()} >= {
        "summary.json", "table.md", "success.png", "training.png"}
    run_script(ROOT / "recipes" / "lerobot_parity.py", args)  # both arms reused, not retrained
    second = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert second["wall_time_s"]["original"] == first["wall_time_s"]["original"]
    assert second["wall_time_s"]["this_invocation"] < first["wall_time_s"]["this_invocation"]
