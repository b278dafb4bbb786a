"""The simulated-demo dataset format (envs/dataset.py): round trip, filters, atomic/resumable writes,
validation errors, and the trainer's `sim` source."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from configs import get_config
from envs import dataset as ds
from envs.dataset import DatasetError, DatasetMeta, DemoWriter, TaskMeta, load_demos, read_meta, read_shard
from tpflow_jax.data.sources import make_source

REPO = Path(__file__).resolve().parent.parent
DQ, DA, S = 10, 7, 32  # the tiny config's state_dim, action_dim, image_size


def make_meta(**changes) -> DatasetMeta:
    kw = dict(suite="unit", action_mode="joint", control_hz=30.0,
              state_fields=[f"q{i}" for i in range(DQ)], action_fields=[f"a{i}" for i in range(DA)],
              image_size=S, generator={"expert": "scripted", "version": 1})
    return DatasetMeta(**(kw | changes))


def make_batch(e: int, t: int, seed: int, *, image: bool = True, hidden: int | None = 3,
               success=None, min_len: int | None = None) -> dict:
    rng = np.random.default_rng(seed)
    b = {
        "state": rng.standard_normal((e, t, DQ)).astype(np.float32),
        "actions": rng.standard_normal((e, t, DA)).astype(np.float32),
        "lengths": rng.integers(min_len or 1, t + 1, e).astype(np.int32),
        "phase": rng.integers(0, 4, (e, t)).astype(np.int8),
        "success": np.asarray(success if success is not None else rng.random(e) < 0.7, bool),
        "seed": np.arange(seed * 100, seed * 100 + e, dtype=np.int64),
    }
    if image:
        b["image"] = rng.integers(0, 256, (e, t, S, S, 3), dtype=np.uint8)
    if hidden:
        b["hidden"] = rng.standard_normal((e, hidden)).astype(np.float32)
    return b


TASKS = [TaskMeta("pick_red", "pick up the red cube", "source", "pick"),
         TaskMeta("push_blue", "push the blue cube left", "target", "push")]


def write_two_by_two(root) -> dict:
    """2 tasks x 2 shards (T differs between shards); returns the batches written."""
    written = {}
    with DemoWriter(root, make_meta()) as w:
        for ti, task in enumerate(TASKS):
            for si, t in enumerate((5, 7)):
                batch = make_batch(3 + si, t, seed=10 * ti + si)
                assert w.write_shard(task, batch, info={"wall_s": 0.1}) == si
                written[(task.name, si)] = batch
    return written


def expected(written, name, keys, successful_only=True):
    """Reference concatenation: shards in order, padded in time with zeros."""
    parts = [written[(name, i)] for i in range(2)]
    t_max = max(p["state"].shape[1] for p in parts)
    out = {}
    for key in keys:
        xs = []
        for p in parts:
            x = p[key][p["success"]] if successful_only else p[key]
            if x.ndim >= 2 and key not in ("hidden",):
                x = np.pad(x, [(0, 0), (0, t_max - x.shape[1])] + [(0, 0)] * (x.ndim - 2))
            xs.append(x)
        out[key] = np.concatenate(xs)
    return out


def test_round_trip_images_and_mmap(tmp_path):
    written = write_two_by_two(tmp_path)
    demos = load_demos(tmp_path, successful_only=False, extras=("phase", "success", "seed", "hidden"))
    assert sorted(demos) == ["pick_red", "push_blue"]
    for task in TASKS:
        got, want = demos[task.name], expected(written, task.name, list(ds.ARRAYS), successful_only=False)
        assert got["instruction"] == task.instruction
        assert got["state"].shape == (7, 7, DQ) and got["image"].shape == (7, 7, S, S, 3)
        for key, x in want.items():
            assert got[key].dtype == ds.ARRAYS[key][0], key
            np.testing.assert_array_equal(got[key], x, err_msg=key)
    meta = read_meta(tmp_path)
    assert meta["format"] == "tpflow-sim-demos" and meta["version"] == 1
    assert DatasetMeta.from_json(meta["meta"]) == make_meta()
    entry = meta["tasks"]["push_blue"]
    assert (entry["split"], entry["group"], entry["episodes"]) == ("target", "push", 7)
    assert [s["dir"] for s in entry["shards"]] == ["shard-00000", "shard-00001"]
    shard = read_shard(tmp_path, "pick_red", 1)
    assert isinstance(shard["image"], np.memmap) and shard["image"].shape == (4, 7, S, S, 3)
    np.testing.assert_array_equal(shard["image"], written[("pick_red", 1)]["image"])
    assert shard["info"]["info"] == {"wall_s": 0.1}
    assert ds.verify_dataset(tmp_path) == {"pick_red": 7, "push_blue": 7}
    assert not any(p.name.startswith(".shard") for p in tmp_path.rglob("*"))


def test_filters(tmp_path):
    written = write_two_by_two(tmp_path)
    demos = load_demos(tmp_path)  # successful_only=True by default
    for task in TASKS:
        want = expected(written, task.name, ["state", "lengths", "image"])
        np.testing.assert_array_equal(demos[task.name]["state"], want["state"])
        np.testing.assert_array_equal(demos[task.name]["image"], want["image"])
        np.testing.assert_array_equal(demos[task.name]["lengths"], want["lengths"])
    assert list(load_demos(tmp_path, split="target")) == ["push_blue"]
    assert list(load_demos(tmp_path, tasks=["pick_red"])) == ["pick_red"]
    small = load_demos(tmp_path, successful_only=False, max_episodes_per_task=4, with_images=False)
    assert set(small["pick_red"]) == {"state", "actions", "lengths", "instruction"}
    ref = expected(written, "pick_red", ["actions"], successful_only=False)["actions"][:4]
    np.testing.assert_array_equal(small["pick_red"]["actions"], ref)
    with pytest.raises(DatasetError, match=r"unknown task 'pick_rde'.*pick_red.*Valid tasks"):
        load_demos(tmp_path, tasks=["pick_rde"])
    with pytest.raises(DatasetError, match="not in split 'source'"):
        load_demos(tmp_path, split="source", tasks=["push_blue"])
    with pytest.raises(DatasetError, match="no episodes selected"):
        load_demos(tmp_path, split="diagnostic")
    with pytest.raises(DatasetError, match="split='train'"):
        load_demos(tmp_path, split="train")


def test_failed_only_task_is_dropped_and_empty_result_errors(tmp_path):
    with DemoWriter(tmp_path, make_meta(image_size=None)) as w:
        w.write_shard(TASKS[0], make_batch(3, 4, 0, image=False, success=[True, False, True]))
        w.write_shard(TASKS[1], make_batch(2, 4, 1, image=False, success=[False, False]))
    with pytest.warns(UserWarning, match="push_blue"):
        demos = load_demos(tmp_path)
    assert list(demos) == ["pick_red"] and demos["pick_red"]["lengths"].shape == (2,)
    assert "image" not in demos["pick_red"]
    with pytest.raises(DatasetError, match="no episodes selected.*without successful episodes"):
        load_demos(tmp_path, tasks=["push_blue"])


def test_resume_lists_and_skips_shards(tmp_path):
    write_two_by_two(tmp_path)
    with DemoWriter(tmp_path, make_meta(), resume=True) as w:
        assert w.completed_shards() == {"pick_red": [0, 1], "push_blue": [0, 1]}
        assert w.has_shard("pick_red", 1) and not w.has_shard("pick_red", 2)
        with pytest.raises(DatasetError, match="shard 1 is already written"):
            w.write_shard(TASKS[0], make_batch(2, 5, 99), index=1)
        generated = []
        for i in range(4):  # a generator's resume loop
            if not w.has_shard("pick_red", i):
                w.write_shard(TASKS[0], make_batch(2, 5, 50 + i), index=i)
                generated.append(i)
        assert generated == [2, 3]
        with pytest.raises(DatasetError, match="field instruction: stored 'pick up the red cube', given 'other'"):
            w.write_shard(TaskMeta("pick_red", "other", "source", "pick"), make_batch(2, 5, 1))
    assert read_meta(tmp_path)["tasks"]["pick_red"]["episodes"] == 3 + 4 + 2 + 2
    assert load_demos(tmp_path, successful_only=False, tasks=["pick_red"])["pick_red"]["state"].shape[0] == 11


def test_open_refusals_and_metadata_mismatch(tmp_path):
    write_two_by_two(tmp_path)
    with pytest.raises(DatasetError, match="action_mode: stored 'joint', given 'ee'"):
        DemoWriter(tmp_path, make_meta(action_mode="ee"), resume=True)
    with pytest.raises(DatasetError, match="generator.version: stored 1, given 2"):
        DemoWriter(tmp_path, make_meta(generator={"expert": "scripted", "version": 2}), resume=True)
    with pytest.raises(DatasetError, match="already holds a tpflow-sim-demos dataset .*resume=True.*overwrite=True"):
        DemoWriter(tmp_path, make_meta())
    with DemoWriter(tmp_path, make_meta(action_mode="ee"), overwrite=True) as w:
        assert w.completed_shards() == {}
        with pytest.raises(DatasetError, match="another DemoWriter holds"):
            DemoWriter(tmp_path, make_meta(action_mode="ee"), resume=True)
    assert read_meta(tmp_path)["meta"]["action_mode"] == "ee"
    assert not (tmp_path / "tasks" / "pick_red").exists()  # old shards deleted
    foreign = tmp_path / "elsewhere"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match=r"not empty and holds no dataset.json.*notes.txt"):
        DemoWriter(foreign, make_meta(), overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_crash_during_shard_commit(tmp_path, monkeypatch):
    write_two_by_two(tmp_path)
    before = load_demos(tmp_path, successful_only=False)

    def failing_rename(src, dst):
        raise OSError("simulated crash during the shard rename")

    with DemoWriter(tmp_path, make_meta(), resume=True) as w:
        monkeypatch.setattr(ds.os, "rename", failing_rename)
        with pytest.raises(OSError, match="simulated crash"):
            w.write_shard(TASKS[0], make_batch(2, 5, 7))
        monkeypatch.undo()
        assert w.completed_shards("pick_red") == [0, 1]
    after = load_demos(tmp_path, successful_only=False)
    for name in before:
        np.testing.assert_array_equal(after[name]["state"], before[name]["state"])
    assert not list((tmp_path / "tasks" / "pick_red").glob(".shard-*"))


def test_crash_after_rename_before_listing(tmp_path, monkeypatch):
    """The shard is renamed into place but dataset.json is not updated: invisible, then deleted."""
    write_two_by_two(tmp_path)

    def failing_table_write(path, text):
        raise OSError("simulated crash before dataset.json update")

    with DemoWriter(tmp_path, make_meta(), resume=True) as w:
        monkeypatch.setattr(ds, "atomic_write_text", failing_table_write)
        with pytest.raises(OSError, match="simulated crash"):
            w.write_shard(TASKS[0], make_batch(2, 5, 7))
        monkeypatch.undo()
        assert w.completed_shards("pick_red") == [0, 1]
    orphan = tmp_path / "tasks" / "pick_red" / "shard-00002"
    assert orphan.is_dir()
    assert load_demos(tmp_path, successful_only=False)["pick_red"]["state"].shape[0] == 7
    with DemoWriter(tmp_path, make_meta(), resume=True) as w:
        assert not orphan.exists()
        assert w.write_shard(TASKS[0], make_batch(2, 5, 7)) == 2


def test_hard_kill_mid_shard_leaves_temp_dir_cleaned_on_reopen(tmp_path):
    """A process killed mid-shard (os._exit, no cleanup) leaves a temp dir that readers ignore."""
    write_two_by_two(tmp_path)
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(REPO)!r})
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from envs import dataset as ds
        from test_dataset import TASKS, make_batch, make_meta
        real_save = ds._save_npy
        def dying_save(path, x):
            real_save(path, x)
            if path.name == "actions.npy":
                os._exit(3)
        ds._save_npy = dying_save
        w = ds.DemoWriter({str(tmp_path)!r}, make_meta(), resume=True)
        w.write_shard(TASKS[1], make_batch(2, 6, 9))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    task_dir = tmp_path / "tasks" / "push_blue"
    leftovers = list(task_dir.glob(".shard-00002.tmp-*"))
    assert len(leftovers) == 1 and (leftovers[0] / "state.npy").exists()
    assert load_demos(tmp_path, successful_only=False)["push_blue"]["state"].shape[0] == 7
    with DemoWriter(tmp_path, make_meta(), resume=True) as w:  # lock was released by the kill
        assert not list(task_dir.glob(".shard-*"))
        assert w.completed_shards("push_blue") == [0, 1]


def test_corrupt_shards_are_reported(tmp_path):
    write_two_by_two(tmp_path)
    shard = tmp_path / "tasks" / "pick_red" / "shard-00001"
    np.save(shard / "state.npy", np.zeros((4, 7, DQ - 1), np.float32))
    with pytest.raises(DatasetError, match=r"shard-00001/state.npy: field 'state' has shape \(4, 7, 9\), "
                                           r"shard.json says \(4, 7, 10\)"):
        load_demos(tmp_path)
    np.save(shard / "state.npy", np.zeros((4, 7, DQ), np.float64))
    with pytest.raises(DatasetError, match=r"state.npy: field 'state' has dtype float64, shard.json says float32"):
        load_demos(tmp_path)
    np.save(shard / "state.npy", np.zeros((4, 7, DQ), np.float32))  # right shape, wrong content
    load_demos(tmp_path)
    with pytest.raises(DatasetError, match="state.npy: field 'state': content checksum differs"):
        load_demos(tmp_path, verify=True)
    (shard / "actions.npy").unlink()
    with pytest.raises(DatasetError, match="actions.npy: array file of field 'actions' is missing"):
        load_demos(tmp_path)
    info = json.loads((shard / "shard.json").read_text())
    info["arrays"]["state"]["shape"] = [4, 7, 3]
    (shard / "shard.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"shard.json: arrays\['state'\].shape=\(4, 7, 3\), expected \(4, 7, 10\)"):
        load_demos(tmp_path)


def test_dataset_json_errors(tmp_path):
    with pytest.raises(DatasetError, match="no dataset.json.*gen-demos"):
        load_demos(tmp_path / "missing")
    write_two_by_two(tmp_path)
    data = json.loads((tmp_path / "dataset.json").read_text())
    (tmp_path / "dataset.json").write_text(json.dumps(data | {"version": 2}))
    with pytest.raises(DatasetError, match="field 'version' is 2, this reader understands version 1"):
        read_meta(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps(data | {"format": "other"}))
    with pytest.raises(DatasetError, match="field 'format' is 'other', expected 'tpflow-sim-demos'"):
        load_demos(tmp_path)


def test_writer_validates_batches(tmp_path):
    with DemoWriter(tmp_path, make_meta()) as w:
        bad = make_batch(2, 5, 0)
        bad["actions"] = bad["actions"][..., :3]
        with pytest.raises(DatasetError, match=r"field 'actions' has shape \(2, 5, 3\), expected \(2, 5, 7\)"):
            w.write_shard(TASKS[0], bad)
        with pytest.raises(DatasetError, match="has no field 'image' but the dataset meta says image_size=32"):
            w.write_shard(TASKS[0], make_batch(2, 5, 0, image=False))
        bad = make_batch(2, 5, 0)
        bad["lengths"][1] = 6
        with pytest.raises(DatasetError, match="episode 1 has length 6, expected 1..T=5"):
            w.write_shard(TASKS[0], bad)
        with pytest.raises(DatasetError, match="split='train'"):
            w.write_shard(TaskMeta("x", "do x", "train"), make_batch(2, 5, 0))
        with pytest.raises(DatasetError, match="task field name='../x'"):
            w.write_shard(TaskMeta("../x", "do x", "source"), make_batch(2, 5, 0))
        assert w.completed_shards() == {}
    with pytest.raises(DatasetError, match="action_mode='cartesian'"):
        make_meta(action_mode="cartesian")


def _sim_dataset(root, num_tasks=5, episodes=8, image=True):
    with DemoWriter(root, make_meta(image_size=S if image else None)) as w:
        for i in range(num_tasks):
            task = TaskMeta(f"task{i}", f"do thing {i}", "source" if i < 4 else "target", "g")
            w.write_shard(task, make_batch(episodes, 12 + i, i, image=image, min_len=8,
                                           success=np.arange(episodes) != 0))


def test_make_source_sim(tmp_path):
    _sim_dataset(tmp_path)
    cfg = get_config("tiny", ["data.source=sim", f"data.root={tmp_path}", "data.suite=source",
                              "data.demos_per_task=7"])
    source = make_source(cfg)
    assert sorted(source.sampler.names) == ["task0", "task1", "task2", "task3"]
    assert all(t["lengths"].shape == (7,) for t in source.sampler._tasks)
    batch, fake = source.next(), cfg.fake_batch()
    assert batch.keys() == fake.keys()
    for part in ("support_a", "support_b", "query"):
        assert batch[part].keys() == fake[part].keys(), part
        for key, x in batch[part].items():
            want = fake[part][key]
            assert x.dtype == want.dtype, (part, key)
            if part == "query" or key in ("lengths", "text_tokens"):
                assert x.shape == want.shape, (part, key)
            else:  # (B, K_max, T', ...): the T' frames per demo the support tokenizer reads
                assert x.shape[:2] == want.shape[:2] and x.shape[3:] == want.shape[3:], (part, key)
                assert x.shape[2] == cfg.model.tokens_per_demo, (part, key)
    assert batch["support_a"]["image"].shape == (4, 3, cfg.model.tokens_per_demo, S, S, 3)
    assert set(np.unique(batch["support_a"]["lengths"])) <= {0, cfg.model.tokens_per_demo}
    assert batch["query"]["actions"].shape == (4, 2, 8, DA)
    state_only = get_config("tiny", ["data.source=sim", f"data.root={tmp_path}", "data.suite=all",
                                     "model.obs.use_image=false"])
    src = make_source(state_only)
    assert len(src.sampler.names) == 5 and "image" not in src.next()["query"]


def test_make_source_sim_errors(tmp_path):
    cfg = get_config("tiny", ["data.source=sim"])
    with pytest.raises(ValueError, match=r"data.root=''.*tpflow-jax gen-demos"):
        make_source(cfg)
    _sim_dataset(tmp_path, num_tasks=4, image=False)
    cfg = get_config("tiny", ["data.source=sim", f"data.root={tmp_path}"])
    with pytest.raises(ValueError, match=r"model.obs.image_size=32: the dataset .* stores no images"):
        make_source(cfg)
    other = tmp_path / "img64"
    with DemoWriter(other, make_meta(image_size=64)):
        pass
    cfg = get_config("tiny", ["data.source=sim", f"data.root={other}"])
    with pytest.raises(ValueError, match=r"model.obs.image_size=32: the dataset .* stores 64x64 images"):
        make_source(cfg)
