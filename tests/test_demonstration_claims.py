"""A training directory is claimed for the demonstrations it trains on (recipes/utils.py
claim_out_dir, demonstrations_id): recipes share directories in the user cache, so one may hold
a policy trained on other demonstrations, which must never be loaded as this run's."""
from __future__ import annotations

import json

import pytest
from _recipes import ROOT
from omegaconf import OmegaConf


@pytest.fixture
def utils(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    import utils

    return utils


def _cfg(**dataset):
    return OmegaConf.create({
        "seed": 0, "state_only": False,
        "env": {"simulator": "metaworld", "image_size": 64, "max_episode_steps": None,
                "kwargs": {}},
        "dataset": {"source": "scripted", "demos_per_task": 20, "stop_after_success": 10,
                    "env_kwargs": {}, **dataset},
    })


def test_a_fresh_directory_is_claimed_and_then_accepted(utils, tmp_path):
    data = {"reach-v3": "px64_20demos_seed0_0123"}
    utils.claim_out_dir(tmp_path / "run", data)
    marker = tmp_path / "run" / utils.DEMONSTRATIONS_MARKER
    assert json.loads(marker.read_text()) == {"demonstrations": data}
    (tmp_path / "run" / "checkpoints").mkdir()
    (tmp_path / "run" / "checkpoints" / "ckpt_000000250.pt").write_bytes(b"")
    utils.claim_out_dir(tmp_path / "run", data)  # its own checkpoints: resumed


def test_a_policy_trained_on_other_demonstrations_is_refused(utils, tmp_path):
    utils.claim_out_dir(tmp_path, {"reach-v3": "px64_20demos_seed0_0123"})
    with pytest.raises(utils.ConfigError, match="trained on other demonstrations"):
        utils.claim_out_dir(tmp_path, {"reach-v3": "px64_20demos_seed0_4567"})


def test_checkpoints_that_do_not_record_their_demonstrations_are_refused(utils, tmp_path):
    (tmp_path / "policy").mkdir()
    with pytest.raises(utils.ConfigError, match="does not record its demonstrations"):
        utils.claim_out_dir(tmp_path, {"reach-v3": "px64_20demos_seed0_0123"})
    assert not (tmp_path / utils.DEMONSTRATIONS_MARKER).exists()  # nothing claimed


def test_the_demonstrations_id_is_the_cache_entry_and_follows_the_expert_version(
        utils, monkeypatch):
    from sureflow_rl.collectors import policies
    from sureflow_rl.collectors.cache import entry_path

    ids = utils.demonstrations_id(_cfg(), ["reach-v3"])
    request = utils.scripted_request(_cfg())
    assert ids == {"reach-v3": entry_path(ROOT, request.task_request("reach-v3")).name}
    assert ids != utils.demonstrations_id(_cfg(demos_per_task=10), ["reach-v3"])
    monkeypatch.setitem(policies.EXPERT_VERSIONS, "metaworld", 99)
    assert ids != utils.demonstrations_id(_cfg(), ["reach-v3"])
    assert utils.demonstrations_id(_cfg(source="dir"), ["reach-v3"]) is None
