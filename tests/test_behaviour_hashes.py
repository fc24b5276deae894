"""Collection and evaluation reproduce the committed digests of tests/data/behaviour_hashes.json.

The digests were recorded before the evaluation harness left ``sureflow_rl.collectors``; equal
digests say the demonstrations and the evaluation records of the named tasks and seeds are
bit-identical. A mismatch names the case and the part (``state``, ``pixels``, ``records``; a
learned policy's ``actions`` are values, compared at a tolerance): a ``pixels``-only mismatch
points at the renderer (another MuJoCo build or GPU driver), not at the code. See
tests/_behaviour_hashes.py.
"""
from __future__ import annotations

import importlib.util

import pytest
import torch

import _behaviour_hashes as bh


def _compare(simulator: str) -> None:
    expected = bh.stored(simulator)
    actual = bh.CASES[simulator]()
    assert sorted(actual) == sorted(expected)
    mismatches = {
        f"{case}.{part}": (digest, actual[case].get(part))
        for case, parts in expected.items()
        for part, digest in parts.items()
        if part != "actions" and actual[case].get(part) != digest
    }
    assert not mismatches, f"digests (committed, now) differ: {mismatches}"
    for case, parts in expected.items():
        if "actions" in parts:
            torch.testing.assert_close(
                torch.tensor(actual[case]["actions"]), torch.tensor(parts["actions"]),
                atol=bh.ACTION_TOLERANCE, rtol=bh.ACTION_TOLERANCE,
                msg=lambda m, case=case: f"{case}.actions differ from the committed ones: {m}")


@pytest.mark.slow
def test_metaworld_collection_and_evaluation_match_the_committed_digests():
    pytest.importorskip("metaworld")
    _compare("metaworld")


@pytest.mark.libero
def test_libero_collection_and_evaluation_match_the_committed_digests():
    if importlib.util.find_spec("libero") is None:
        pytest.skip("needs the LIBERO virtual environment (scripts/libero_env.sh)")
    _compare("libero")
