from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Unbounded
from torchrl.envs import StepCounter, TransformedEnv, Transform
from torchrl.envs.custom import ToyVLAEnv

from sureflow_rl.collectors import collect_demonstrations, task_seed
from sureflow_rl.data import DemonstrationDataset, DemonstrationDatasetError
from sureflow_rl.envs.transforms import StopAfterSuccess

SUCCESS_STEPS = 3


def toy_env(task: str, seed: int):
    """Tracking-mode ToyVLAEnv: an oracle succeeds after SUCCESS_STEPS steps, random never."""
    env = ToyVLAEnv(
        action_dim=2, state_dim=4, success_steps=SUCCESS_STEPS, seed=seed,
        image_shape=(3, 8, 8), instruction=f"track the target ({task})",
    )
    return TransformedEnv(env, StepCounter(12))


def oracle(task, env):
    return TensorDictModule(
        lambda s: s[..., 2:4], in_keys=[("observation", "state")], out_keys=["action"]
    )


def _collect(path, **kw):
    kw = {
        "env_factory": toy_env, "policy": oracle, "progress": False, "stop_after_success": None,
        **kw,
    }
    return collect_demonstrations("toy", ["a", "b"], 3, path, **kw)


def test_collect_round_trip(tmp_path):
    summary = _collect(tmp_path / "d1")
    assert not summary.reused
    assert {t: (s.successes, s.attempts) for t, s in summary.per_task.items()} == {
        "a": (3, 3), "b": (3, 3)
    }
    ds = summary.dataset()
    assert len(ds) == 6 * SUCCESS_STEPS and ds.num_episodes == 6
    assert ds.instructions == {"a": "track the target (a)", "b": "track the target (b)"}
    assert ds.metadata["cameras"] == ["image"]
    # the stored actions are the oracle's: the target read off the stored state of the same step
    assert torch.equal(
        ds.data["action"].as_subclass(torch.Tensor), ds.data["observation", "state"][:, 2:4]
    )
    assert ds.data["next", "success"].view(6, SUCCESS_STEPS)[:, -1].all()
    assert ds.data["observation", "image"].shape[1:] == (3, 8, 8)
    # deterministic: the same request elsewhere gives identical tensors (seeded envs)
    ds2 = _collect(tmp_path / "d2").dataset()
    for key in ds.data.keys(True, True):
        assert torch.equal(
            ds.data[key].as_subclass(torch.Tensor), ds2.data[key].as_subclass(torch.Tensor)
        ), key


def test_serial_envs_and_stop_after_success(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a"], 4, tmp_path / "d", env_factory=toy_env, policy=oracle, progress=False,
        num_envs=2, parallel=False, stop_after_success=0,
    )
    assert summary.per_task["a"].successes == 4
    ds = summary.dataset()
    assert ds.episode_lengths.tolist() == [SUCCESS_STEPS] * 4
    # one seed per attempt, from the task name (not one per env copy)
    assert ds.metadata["collection"]["a"]["seeds"] == [task_seed(0, "a", i) for i in range(4)]
    assert len(set(ds.metadata["collection"]["a"]["seeds"])) == 4


def test_stop_after_success_transform():
    env = TransformedEnv(
        ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1, seed=0), StopAfterSuccess(2)
    )
    env.append_transform(StepCounter(50))
    # ToyVLAEnv terminates at success itself; a policy off-target then never finishes before 50
    td = env.rollout(50, lambda td: td.set("action", td["observation", "state"][..., 2:4]))
    assert td.shape[0] == 1  # terminated by the env at the success step
    with pytest.raises(KeyError, match="success"):
        TransformedEnv(ToyVLAEnv(), StopAfterSuccess(1)).rollout(2)


def _random_for_a(task, env):
    from sureflow_rl.collectors import make_collection_policy

    return make_collection_policy("random" if task == "a" else oracle, "toy", task, env)


def test_failed_attempts_are_counted_not_stored(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a", "b"], 2, tmp_path / "d", env_factory=toy_env, policy=_random_for_a,
        progress=False, max_attempts_factor=2,
    )
    s = summary.per_task["a"]
    assert (s.successes, s.attempts, s.failures) == (0, 4, 4)
    assert summary.per_task["b"].successes == 2
    assert "a" in summary.table()
    ds = summary.dataset()
    assert ds.num_episodes == 2 and (ds.data["task_id"] == 1).all()
    assert ds.metadata["per_task"]["a"] == {"episodes": 0, "steps": 0, "attempts": 4, "failures": 4}
    with pytest.raises(RuntimeError, match="no successful episode"):
        collect_demonstrations("toy", ["a"], 1, tmp_path / "e", env_factory=toy_env,
                               policy="random", progress=False)
    assert not (tmp_path / "e").exists()


def test_random_policy_without_success_filter(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a"], 2, tmp_path / "d", env_factory=toy_env, policy="random", progress=False,
        require_success=False,
    )
    assert summary.per_task["a"].successes == 2
    assert summary.dataset().episode_lengths.tolist() == [12, 12]


def _entry(summary, task):
    return Path(summary.per_task[task].path)


def test_reuse_on_disk_and_refusals(tmp_path):
    path = tmp_path / "d"
    first = _collect(path)
    markers = {t: _entry(first, t) / "COMPLETE" for t in ("a", "b")}
    mtimes = {t: m.stat().st_mtime_ns for t, m in markers.items()}
    again = _collect(path)
    assert again.reused and {t: m.stat().st_mtime_ns for t, m in markers.items()} == mtimes
    assert again.per_task["a"].successes == 3
    # another request is a new cache entry next to the first one, never a refusal
    more = collect_demonstrations("toy", ["a", "b"], 4, path, env_factory=toy_env, policy=oracle,
                                  progress=False, stop_after_success=None)
    assert not more.reused and more.per_task["a"].successes == 4
    assert _entry(more, "a") != _entry(first, "a") and markers["a"].exists()
    assert more.dataset().num_episodes == 8
    # partial entry (no completion marker): named in the error, redone with overwrite=True
    markers["a"].unlink()
    with pytest.raises(DemonstrationDatasetError, match="partial") as err:
        _collect(path)
    assert str(_entry(first, "a")) in str(err.value)
    redone = _collect(path, overwrite=True)
    assert not redone.reused and _entry(redone, "a") == _entry(first, "a")
    assert DemonstrationDataset.load(_entry(redone, "a")).num_episodes == 3
    # corrupt entry
    os.truncate(_entry(first, "b") / "data" / "action.memmap", 8)
    with pytest.raises(DemonstrationDatasetError, match="corrupt") as err:
        _collect(path)
    assert str(_entry(first, "b")) in str(err.value)
    # the cache root is not a dataset directory: the error says what it is
    with pytest.raises(DemonstrationDatasetError, match="demonstration cache"):
        DemonstrationDataset.load(path)


def _leaves(ds, episodes=None):
    """{key: plain tensor} of the dataset, or of the given episode indices (in that order)."""
    data = ds.data
    if episodes is not None:
        slices = ds.episode_slices()
        data = torch.cat([data[slices[i]] for i in episodes]) if episodes else data[:0]
    return {k: data[k].as_subclass(torch.Tensor) for k in data.keys(True, True)}


def _assert_equal(a, b, skip=()):
    assert a.keys() == b.keys()
    for key in a:
        if key in skip:
            continue
        assert a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key


def _episodes_of(ds, task):
    return [i for i, t in enumerate(ds.episode_task_ids.tolist()) if ds.tasks[t] == task]


def test_cache_is_per_task_and_shared_by_task_lists(tmp_path):
    root = tmp_path / "cache"
    ab = _collect(root)
    b_entry = _entry(ab, "b")
    b_mtime = (b_entry / "COMPLETE").stat().st_mtime_ns
    bc = collect_demonstrations("toy", ["b", "c"], 3, root, env_factory=toy_env, policy=oracle,
                                progress=False, stop_after_success=None)
    assert bc.per_task["b"].reused and not bc.per_task["c"].reused and not bc.reused
    assert _entry(bc, "b") == b_entry and (b_entry / "COMPLETE").stat().st_mtime_ns == b_mtime
    ds_ab, ds_bc = ab.dataset(), bc.dataset()
    assert ds_bc.tasks == ["b", "c"] and ds_bc.instruction_list == [
        "track the target (b)", "track the target (c)"
    ]
    assert ds_bc.episode_task_ids.tolist() == [0, 0, 0, 1, 1, 1]
    assert ds_bc.data["episode"].as_subclass(torch.Tensor).unique().tolist() == list(range(6))
    # "b" is bit-identical in both datasets (up to its task id / episode numbering)
    _assert_equal(_leaves(ds_ab, _episodes_of(ds_ab, "b")),
                  _leaves(ds_bc, _episodes_of(ds_bc, "b")), skip=("task_id", "episode"))
    # the same task list in another order: the same data per task, task ids follow the order
    ba = collect_demonstrations("toy", ["b", "a"], 3, tmp_path / "other", env_factory=toy_env,
                                policy=oracle, progress=False, stop_after_success=None)
    ds_ba = ba.dataset()
    assert ds_ba.tasks == ["b", "a"] and ds_ba.episode_task_ids.tolist() == [0, 0, 0, 1, 1, 1]
    for task in ("a", "b"):
        _assert_equal(_leaves(ds_ab, _episodes_of(ds_ab, task)),
                      _leaves(ds_ba, _episodes_of(ds_ba, task)), skip=("task_id", "episode"))
    # the memory-mapped assembly (in_memory=False) holds the same tensors, and is reused
    on_disk = bc.dataset(in_memory=False)
    assert Path(on_disk.path).parent.parent == root and on_disk.tasks == ["b", "c"]
    _assert_equal(_leaves(ds_bc), _leaves(on_disk))
    assert DemonstrationDataset.load(on_disk.path).num_episodes == 6
    marker = Path(on_disk.path) / "COMPLETE"
    mtime = marker.stat().st_mtime_ns
    assert bc.dataset(in_memory=False).path == on_disk.path and marker.stat().st_mtime_ns == mtime
    # a standalone copy (dataset.source=dir, calibration.dataset_dir)
    exported = bc.export(tmp_path / "export")
    _assert_equal(_leaves(ds_bc), _leaves(DemonstrationDataset.load(tmp_path / "export")))
    assert exported.tasks == ["b", "c"]
    with pytest.raises(FileExistsError, match="export"):
        bc.export(tmp_path / "export")
    assert not list(root.rglob(".tmp-*")) and not list(tmp_path.glob(".tmp-*"))


def picky_oracle(task, env):
    """Tracks the target only when its first coordinate is > -0.1: the other attempts fail (and run
    4x longer), so episodes of parallel env copies finish out of attempt order."""
    def act(state):
        target = state[..., 2:4]
        return torch.where(target[..., :1] > -0.1, target, target + 0.5)

    return TensorDictModule(act, in_keys=[("observation", "state")], out_keys=["action"])


@pytest.mark.parametrize("policy", [picky_oracle, "random"])
def test_same_demonstrations_for_any_num_envs(tmp_path, policy):
    kw = {"env_factory": toy_env, "policy": policy, "progress": False, "stop_after_success": None,
          "parallel": False, "max_attempts_factor": 4}
    if policy == "random":
        kw["require_success"] = False
    runs = [collect_demonstrations("toy", ["a"], 4, tmp_path / f"n{n}", num_envs=n, **kw)
            for n in (1, 2, 3)]
    if policy is picky_oracle:
        assert 0 < runs[0].per_task["a"].failures  # some attempts fail: the order matters
    counts = {(s.per_task["a"].successes, s.per_task["a"].attempts) for s in runs}
    assert len(counts) == 1
    reference = _leaves(runs[0].dataset())
    for summary in runs[1:]:
        _assert_equal(reference, _leaves(summary.dataset()))


def test_lost_race_reuses_the_other_entry(tmp_path, monkeypatch):
    """Two runs sharing the cache: the second to rename its entry into place keeps the first's."""
    from sureflow_rl.collectors import cache

    winner = _collect(tmp_path / "winner")
    root = tmp_path / "shared"
    rename = cache.rename_into_place

    def rename_after_the_other_run(tmp, final):
        # the other run moves its (identical) entry into place just before this one does
        rel = final.relative_to(root)
        shutil.copytree(tmp_path / "winner" / rel, final, dirs_exist_ok=True)
        return rename(tmp, final)

    monkeypatch.setattr(cache, "rename_into_place", rename_after_the_other_run)
    summary = _collect(root)
    assert {t: _entry(summary, t) for t in ("a", "b")} == {
        t: root / _entry(winner, t).relative_to(tmp_path / "winner") for t in ("a", "b")
    }
    assert not list(root.rglob(".tmp-*"))
    _assert_equal(_leaves(winner.dataset()), _leaves(summary.dataset()))


def test_collection_leaves_torch_threads_and_rng_alone(tmp_path):
    """ParallelEnv changes the parent's thread count: a run that collected must train like a run
    that read the cache (same threads, same global RNG)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        rng = torch.get_rng_state()
        collect_demonstrations("toy", ["a"], 2, tmp_path / "d", env_factory=toy_env,
                               policy=_random_for_a, progress=False, require_success=False,
                               num_envs=2, parallel=True, mp_start_method="fork")
        assert torch.get_num_threads() == 1
        assert torch.equal(torch.get_rng_state(), rng)
    finally:
        torch.set_num_threads(threads)


def test_fresh_dataset_equals_the_cached_one(tmp_path):
    """The dataset a collecting run trains on is the one a later run reads back: values, dtypes,
    strides and order."""
    for tasks in (["a"], ["a", "b"]):
        root = tmp_path / "-".join(tasks)
        kw = {"env_factory": toy_env, "policy": oracle, "progress": False,
              "stop_after_success": None}
        fresh = collect_demonstrations("toy", tasks, 2, root, **kw)
        cached = collect_demonstrations("toy", tasks, 2, root, **kw)
        assert not fresh.reused and cached.reused
        for in_memory in (True, False):
            a, b = fresh.dataset(in_memory), cached.dataset(in_memory)
            la, lb = _leaves(a), _leaves(b)
            _assert_equal(la, lb)
            assert all(la[k].stride() == lb[k].stride() for k in la)
            assert a.metadata["tasks"] == b.metadata["tasks"] == tasks


def test_collect_metaworld(tmp_path):
    pytest.importorskip("metaworld")
    summary = collect_demonstrations(
        "metaworld", ["reach-v3"], 2, tmp_path / "mw", pixels=True, image_size=32, progress=False,
        stop_after_success=5,
    )
    assert summary.per_task["reach-v3"].successes == 2
    ds = summary.dataset()
    assert ds.data["observation", "image"].shape[1:] == (3, 32, 32)
    assert ds.data["observation", "wrist_image"].dtype == torch.uint8
    assert ds.data["observation", "env_obs"].shape[1:] == (39,)
    assert ds.instructions["reach-v3"]
    assert ds.metadata["cameras"] == ["image", "wrist_image"]
    # the episodes end 5 steps after the first success
    for sl in ds.episode_slices():
        succ = ds.data["next", "success"][sl].squeeze(-1)
        first = int(succ.nonzero()[0])
        assert sl.stop - sl.start == first + 6
        assert ds.data["next", "truncated"][sl][-1].item()


@pytest.mark.parametrize("pixels", [False, True])
def test_metaworld_same_demonstrations_for_any_num_envs(tmp_path, pixels):
    pytest.importorskip("metaworld")
    runs = [
        collect_demonstrations("metaworld", ["push-v3"], 2, tmp_path / f"n{n}", pixels=pixels,
                               image_size=16, num_envs=n, parallel=False, progress=False,
                               max_episode_steps=150)
        for n in (1, 2)
    ]
    _assert_equal(_leaves(runs[0].dataset()), _leaves(runs[1].dataset()))


@pytest.mark.slow  # spawns worker processes
def test_metaworld_same_demonstrations_for_any_task_workers(tmp_path):
    pytest.importorskip("metaworld")
    tasks = ["push-v3", "reach-v3"]
    runs = [collect_demonstrations("metaworld", tasks, 2, tmp_path / f"w{w}", pixels=False,
                                   num_envs=1, progress=False, max_episode_steps=150,
                                   task_workers=w)
            for w in (1, 2)]
    assert list(runs[1].per_task) == tasks and not runs[1].reused  # the tasks' order
    _assert_equal(_leaves(runs[0].dataset()), _leaves(runs[1].dataset()))


def test_task_workers_refuse_a_policy_that_does_not_pickle(tmp_path):
    with pytest.raises(ValueError, match="do not pickle"):
        _collect(tmp_path, policy=lambda task, env: oracle(task, env), task_workers=2)
    assert not (tmp_path / "toy").exists()  # refused before anything was written


# -- the request as a dataclass; the cache keys of existing caches ----------------------------
def test_cache_entry_names_are_stable():
    """The digests name entries already on disk: a refactoring that changes them orphans every
    existing cache (the values were computed by the flat-argument implementation)."""
    from sureflow_rl.collectors import CollectionRequest
    from sureflow_rl.collectors.cache import entry_path, legacy_request

    def name(request, task):
        return entry_path(Path("root"), request.task_request(task)).relative_to("root").as_posix()

    def legacy_name(request, task):
        key = legacy_request(request.task_request(task))
        return entry_path(Path("root"), key).relative_to("root").as_posix()

    # the scripted expert's entries: named with its version, found under the names they had
    # before the key carried the version
    state = CollectionRequest("metaworld", 1, pixels=False, max_episode_steps=100)
    assert name(state, "reach-v3") == "metaworld/reach-v3/state_1demos_seed0_1dbc522d55b4338f"
    assert legacy_name(state, "reach-v3") == (
        "metaworld/reach-v3/state_1demos_seed0_e9d62787958c21cf")
    px = CollectionRequest("metaworld", 1, image_size=32, max_episode_steps=60,
                           stop_after_success=2)
    assert legacy_name(px, "reach-v3") == "metaworld/reach-v3/px32_1demos_seed0_2de98d15636498b0"
    # no expert, no version field: the name is unchanged
    rand = CollectionRequest("toy", 3, policy="random", require_success=False,
                             stop_after_success=None, max_episode_steps=7, env_kwargs={"x": 1})
    assert name(rand, "a") == "toy/a/px64_3demos_seed0_a9e3efbe19edd880"
    assert legacy_request(rand.task_request("a")) is None


def test_collect_request_equals_the_flat_call(tmp_path):
    from sureflow_rl.collectors import CollectionOptions, CollectionRequest, collect_request

    request = CollectionRequest("toy", 2, seed=4, policy="random", require_success=False,
                                stop_after_success=None, env_kwargs={"x": 1}, env_factory=toy_env)
    options = CollectionOptions(num_envs=2, parallel=False, progress=False)
    summary = collect_request(request, ["a"], tmp_path, options)
    entry = Path(summary.per_task["a"].path)
    assert entry.parent == tmp_path / "toy" / "a"
    assert DemonstrationDataset.load(entry).metadata["request"] == request.task_request("a")
    flat = collect_demonstrations("toy", ["a"], 2, tmp_path, seed=4, num_envs=1, progress=False,
                                  policy="random", require_success=False, stop_after_success=None,
                                  env_kwargs={"x": 1}, env_factory=toy_env)
    assert flat.reused and flat.per_task["a"].path == str(entry)  # same key: the same entry
    with pytest.raises(ValueError, match="demos_per_task"):
        CollectionRequest("toy", 0)
    with pytest.raises(ValueError, match="num_envs"):
        CollectionOptions(num_envs=0)


def test_libero_expert_refuses_a_batched_env_naming_the_task():
    # the LIBERO expert reads the simulator of its env: batched workers keep theirs out of reach
    from torchrl.envs import SerialEnv

    from sureflow_rl.collectors import make_collection_policy

    env = SerialEnv(2, lambda: toy_env("a", 0))  # batch_size (2,), no worker started
    with pytest.raises(ValueError, match=r"LIBERO task 'put_it_away'.*num_envs=1"):
        make_collection_policy("expert", "libero", "put_it_away", env)
    assert env.is_closed  # the refusal came before any worker (and its simulator) was built


def test_default_cache_is_the_user_cache_not_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.setenv("SUREFLOW_CACHE_DIR", str(tmp_path / "user_cache"))
    workdir = tmp_path / "work"
    workdir.mkdir()
    monkeypatch.chdir(workdir)
    summary = collect_demonstrations("toy", ["a"], 2, env_factory=toy_env, policy=oracle,
                                     progress=False, stop_after_success=None)
    assert summary.path == str(tmp_path / "user_cache" / "demos")
    assert Path(summary.per_task["a"].path).is_relative_to(tmp_path / "user_cache" / "demos")
    assert f"cache: {summary.path}" in summary.table()
    assert list(workdir.iterdir()) == []  # nothing under the working directory
    # another working directory reuses it
    other = tmp_path / "other"
    other.mkdir()
    monkeypatch.chdir(other)
    again = collect_demonstrations("toy", ["a"], 2, env_factory=toy_env, policy=oracle,
                                   progress=False, stop_after_success=None)
    assert again.reused and again.per_task["a"].path == summary.per_task["a"].path


@pytest.fixture
def toy_expert(monkeypatch):
    """``policy="expert"`` on the ``toy`` simulator: the oracle, at version 1."""
    from sureflow_rl.collectors import experts, policies

    monkeypatch.setitem(policies.EXPERT_VERSIONS, "toy", 1)
    monkeypatch.setattr(experts, "make_expert", lambda simulator, task, **kw: oracle(task, None))
    return policies.EXPERT_VERSIONS


def _collect_expert(path):
    return collect_demonstrations("toy", ["a"], 2, path, env_factory=toy_env, policy="expert",
                                  progress=False, stop_after_success=None)


def test_a_new_expert_version_never_reuses_old_demonstrations(tmp_path, toy_expert):
    first = _collect_expert(tmp_path)
    request = DemonstrationDataset.load(first.per_task["a"].path).metadata["request"]
    assert request["expert_version"] == 1
    toy_expert["toy"] = 2
    bumped = _collect_expert(tmp_path)
    assert not bumped.reused and bumped.per_task["a"].path != first.per_task["a"].path
    toy_expert["toy"] = 1
    assert _collect_expert(tmp_path).per_task["a"].path == first.per_task["a"].path


def test_an_entry_cached_before_the_expert_version_is_reused(tmp_path, toy_expert, monkeypatch):
    from sureflow_rl.collectors import demonstrations

    with monkeypatch.context() as m:
        # the entry as it was written before the key named the expert's version
        m.setattr(demonstrations, "expert_version", lambda policy, simulator: None)
        old = _collect_expert(tmp_path)
    assert "expert_version" not in DemonstrationDataset.load(
        old.per_task["a"].path).metadata["request"]
    new = _collect_expert(tmp_path)
    assert new.reused and new.per_task["a"].path == old.per_task["a"].path
    toy_expert["toy"] = 2
    assert not _collect_expert(tmp_path).reused  # another version never reads it


def test_episode_records_name_each_kept_attempt(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a"], 3, tmp_path, env_factory=toy_env, policy=picky_oracle, progress=False,
        stop_after_success=None, max_attempts_factor=4,
    )
    stats = summary.per_task["a"]
    assert stats.failures > 0  # some attempts fail: kept attempts are not 0..n-1
    records = stats.episodes
    ds = summary.dataset()
    assert [r["length"] for r in records] == ds.episode_lengths.tolist()
    assert [r["seed"] for r in records] == [task_seed(0, "a", r["attempt"]) for r in records]
    assert len({r["attempt"] for r in records}) == 3
    assert max(r["attempt"] for r in records) < stats.attempts
    # they are stored with the entry: a reused entry and the summary's JSON carry them
    reused = collect_demonstrations(
        "toy", ["a"], 3, tmp_path, env_factory=toy_env, policy=picky_oracle, progress=False,
        stop_after_success=None, max_attempts_factor=4,
    )
    assert reused.reused and reused.per_task["a"].episodes == records
    assert reused.to_dict()["per_task"]["a"]["episodes"] == records


class _StartsFrom(Transform):
    """Writes ``init_state_index`` (the attempt's seed mod 50, like a suite init state) and a
    2-d ``placement`` at every reset and step, as LIBERO's env reports where an episode began."""

    def __init__(self):
        super().__init__(in_keys=[], out_keys=["init_state_index", "placement"])
        self._start = 0

    def _reset(self, tensordict, tensordict_reset):
        self._start += 1
        return self._write(tensordict_reset)

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def _write(self, td):
        td.set("init_state_index", torch.tensor(self._start, dtype=torch.int64))
        td.set("placement", torch.tensor([0.5, float(self._start)]))
        return td

    def transform_observation_spec(self, observation_spec):
        observation_spec["init_state_index"] = Unbounded(shape=(), dtype=torch.int64)
        observation_spec["placement"] = Unbounded(shape=(2,), dtype=torch.float32)
        return observation_spec


def test_episode_records_carry_where_the_env_says_each_episode_started(tmp_path):
    def env_with_start(task, seed):
        return toy_env(task, seed).append_transform(_StartsFrom())

    summary = collect_demonstrations("toy", ["a"], 2, tmp_path, env_factory=env_with_start,
                                     policy=oracle, progress=False, stop_after_success=None)
    records = summary.per_task["a"].episodes
    starts = [r["init_state_index"] for r in records]
    assert len(set(starts)) == 2  # one value per episode, read at its first step
    assert [r["placement"] for r in records] == [[0.5, float(i)] for i in starts]
