"""LeRobotDataset in and out (tpflow_jax/data/lerobot): sim demos -> v3.0 / v2.1 -> our reader round trip,
joint units, the frame cache, malformed datasets, atomic writes, the trainer's `lerobot` source.

The datasets are written here from a tiny simulated-demo dataset (3 tasks x 3 episodes of 9..12
frames, 32x32 video; two tasks share an instruction, as sim tasks do)."""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import warnings

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pytest.importorskip("av")

from configs import get_config  # noqa: E402
from envs.dataset import DatasetError, DatasetMeta, DemoWriter, TaskMeta, load_demos  # noqa: E402
from envs.sim import ACTION_FIELDS, STATE_FIELDS  # noqa: E402
from envs.so101.constants import JOINT_LIMITS_LEROBOT, JOINT_LIMITS_RAD  # noqa: E402
from tpflow_jax.data.lerobot import (Episode, LeRobotDatasetError, Spec, convert_sim_demos, load_lerobot,  # noqa: E402
                                     open_dataset, sim_state_to_lerobot, write_lerobot)
from tpflow_jax.data.lerobot import units as U  # noqa: E402
from tpflow_jax.data.lerobot import video as V  # noqa: E402

S = 32
TASKS = [TaskMeta("pick_a", "pick up the cube", "source", "pick"), TaskMeta("pick_b", "pick up the cube", "source", "pick"),
         TaskMeta("push", "push the cube left", "target", "push")]
LENGTHS = (12, 9, 11)


def _sim_batch(t: int, task: int, rng) -> dict:
    e = len(LENGTHS)
    lo, hi = JOINT_LIMITS_RAD[:5, 0], JOINT_LIMITS_RAD[:5, 1]
    state = rng.uniform(-1, 1, (e, t, 10)).astype(np.float32)
    state[..., :5] = rng.uniform(lo * 0.95, hi * 0.95, (e, t, 5))
    state[..., 5] = rng.uniform(0, 1, (e, t))
    state[0, 0, 0] = 1.85  # shoulder_pan 106 deg: beyond +-100, so a degrees recording is recognisable
    arm_lo, arm_hi = JOINT_LIMITS_LEROBOT[:5, 0], JOINT_LIMITS_LEROBOT[:5, 1]
    actions = np.concatenate([rng.uniform(arm_lo * 0.95, arm_hi * 0.95, (e, t, 5)), rng.uniform(0, 100, (e, t, 1))], -1)
    k, y, x = np.meshgrid(np.arange(t), np.arange(S), np.arange(S), indexing="ij")
    image = np.zeros((e, t, S, S, 3), np.uint8)  # smooth ramps: within codec error after H.264
    for i in range(e):
        image[i, ..., 0], image[i, ..., 1], image[i, ..., 2] = 40 + 3 * x + 2 * k, 60 + 3 * y + 10 * i, 120 + 20 * task
    return {"state": state, "actions": actions.astype(np.float32), "lengths": np.array(LENGTHS, np.int32),
            "phase": np.zeros((e, t), np.int8), "success": np.ones(e, bool), "seed": np.arange(e), "image": image}


def _write_sim(root, action_mode="joint"):
    meta = DatasetMeta(suite="unit", action_mode=action_mode, control_hz=10.0, state_fields=list(STATE_FIELDS),
                       action_fields=list(ACTION_FIELDS[action_mode]), image_size=S,
                       generator={"env_config": {"camera": "front"}})
    rng = np.random.default_rng(0)
    with DemoWriter(root, meta) as w:
        for i, task in enumerate(TASKS):
            batch = _sim_batch(max(LENGTHS), i, rng)
            if action_mode == "ee":
                batch["actions"] = batch["actions"][..., :1].repeat(7, -1) / 100
            w.write_shard(task, batch)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """{"sim", "v3" (2 episodes per file, degrees), "v21" (range_m100_100)} roots and the sim demos."""
    base = tmp_path_factory.mktemp("lerobot")
    _write_sim(base / "sim")
    convert_sim_demos(base / "sim", base / "v3", episodes_per_file=2)
    convert_sim_demos(base / "sim", base / "v21", version="v2.1", joint_units="range_m100_100")
    return {"base": base, "sim": base / "sim", "v3": base / "v3", "v21": base / "v21", "demos": load_demos(base / "sim")}


def _load(root, tmp_path, **kw):
    return load_lerobot(root, cache_dir=str(tmp_path / "cache"), progress=False, **kw)


def _copy(src, tmp_path, name="copy"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _edit_info(root, change):
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    change(info)
    path.write_text(json.dumps(info))


def _assert_round_trip(got: dict, demos: dict, exact: bool) -> None:
    assert sorted(got) == sorted(demos)  # grouped by sim task although pick_a and pick_b share a task string
    for name, want in demos.items():
        g = got[name]
        assert g["instruction"] == want["instruction"]
        np.testing.assert_array_equal(g["lengths"], want["lengths"])
        for i, n in enumerate(want["lengths"]):
            state, actions = sim_state_to_lerobot(want["state"][i, :n]), want["actions"][i, :n]
            check = np.testing.assert_array_equal if exact else lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4)
            check(g["state"][i, :n], state)  # frame order too
            check(g["actions"][i, :n], actions)
            assert not g["state"][i, n:].any() and not g["image"][i, n:].any()  # padding
            err = np.abs(g["image"][i, :n].astype(int) - want["image"][i, :n])
            assert err.mean() < 3 and err.max() < 40, (name, i, err.mean(), err.max())


def test_v3_layout_and_exact_round_trip(data, tmp_path):
    root = data["v3"]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["codebase_version"], info["fps"], info["robot_type"]) == ("v3.0", 10, "so101_follower")
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (9, 3 * sum(LENGTHS), 2)
    assert info["features"]["observation.state"]["names"] == [f"{j}.pos" for j in U.JOINTS]
    assert info["features"]["observation.images.front"]["shape"] == [S, S, 3]
    assert info["tpflow"]["joint_units"] == "degrees"
    assert sorted(p.name for p in (root / "data" / "chunk-000").iterdir()) == [f"file-00{i}.parquet" for i in range(5)]
    tasks = pa.parquet.read_table(root / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pd.read_parquet: task index
    assert tasks.column("task").to_pylist() == ["pick up the cube", "push the cube left"]
    eps = pa.parquet.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert eps.column("videos/observation.images.front/from_timestamp").to_pylist()[:3] == [0.0, 1.2, 0.0]
    assert eps.column("dataset_from_index").to_pylist()[:3] == [0, 12, 21]
    assert json.loads((root / "meta" / "stats.json").read_text())["action"]["count"] == [3 * sum(LENGTHS)]
    index = open_dataset(root)
    assert [e.group for e in index.episodes] == ["pick_a"] * 3 + ["pick_b"] * 3 + ["push"] * 3
    _assert_round_trip(_load(root, tmp_path, image_size=S), data["demos"], exact=True)


def test_v3_variants_of_real_recordings(data, tmp_path):
    """Task strings as an unnamed pandas index, joint names as {"motors": [...]} in another order."""
    root = _copy(data["v3"], tmp_path)
    tasks = pa.parquet.read_table(root / "meta" / "tasks.parquet")
    meta = json.dumps({"index_columns": ["__index_level_0__"], "columns": []}).encode()
    pa.parquet.write_table(pa.table({"task_index": tasks.column("task_index"), "__index_level_0__": tasks.column("task")})
                           .replace_schema_metadata({b"pandas": meta}), root / "meta" / "tasks.parquet")
    perm = [5, 0, 1, 2, 3, 4]  # gripper first
    for path in (root / "data" / "chunk-000").iterdir():
        t = pa.parquet.read_table(path)
        for key in ("observation.state", "action"):
            x = np.stack(t.column(key).to_pylist())[:, perm].astype(np.float32)
            t = t.set_column(t.column_names.index(key), key, pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), 6))
        pa.parquet.write_table(t, path)
    names = [U.FEATURE_NAMES[i].removesuffix(".pos") for i in perm]
    _edit_info(root, lambda i: [i["features"][k].update(names={"motors": names}) for k in ("observation.state", "action")])
    ref, got = _load(data["v3"], tmp_path), _load(root, tmp_path)
    for name in ref:
        np.testing.assert_array_equal(got[name]["state"], ref[name]["state"])
        np.testing.assert_array_equal(got[name]["actions"], ref[name]["actions"])
        assert got[name]["instruction"] == ref[name]["instruction"]


def test_v21_round_trip_in_range_units(data, tmp_path):
    root = data["v21"]
    assert (root / "videos" / "chunk-000" / "observation.images.front" / "episode_000008.mp4").is_file()
    assert len((root / "meta" / "episodes_stats.jsonl").read_text().splitlines()) == 9
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["codebase_version"], info["tpflow"]["joint_units"]) == ("v2.1", "range_m100_100")
    stored = pa.parquet.read_table(root / "data" / "chunk-000" / "episode_000000.parquet")
    assert np.abs(np.stack(stored.column("observation.state").to_pylist())[:, :5]).max() <= 100
    _assert_round_trip(_load(root, tmp_path, image_size=S), data["demos"], exact=False)


def test_joint_units_detection_override_and_mixing(data, tmp_path):
    v3, v21 = _copy(data["v3"], tmp_path, "v3"), _copy(data["v21"], tmp_path, "v21")
    for root in (v3, v21):
        _edit_info(root, lambda info: info.pop("tpflow"))  # a recording that does not say its units
    ref = _load(data["v3"], tmp_path)
    np.testing.assert_array_equal(_load(v3, tmp_path)["push"]["state"], ref["push"]["state"])  # degrees detected
    with pytest.warns(UserWarning, match="assuming range_m100_100"):
        got = _load(v21, tmp_path)
    np.testing.assert_allclose(got["push"]["actions"], ref["push"]["actions"], atol=1e-4)
    as_degrees = _load(v21, tmp_path, joint_units="degrees")  # explicit: taken as stored, no conversion
    assert np.abs(as_degrees["push"]["state"][..., :5]).max() <= 100
    with pytest.raises(LeRobotDatasetError, match="impossible in range_m100_100"):
        _load(v3, tmp_path, joint_units="range_m100_100")
    with pytest.raises(LeRobotDatasetError, match=r"refusing to mix joint units .*v3 stores degrees.*v21 stores range"), \
            pytest.warns(UserWarning, match="assuming range_m100_100"):
        _load(f"{v3},{v21}", tmp_path)
    raw = _load(v21, tmp_path, joint_units="raw")
    np.testing.assert_array_equal(raw["push"]["state"], as_degrees["push"]["state"])
    # unit functions: calibration file, drive mode, inverse, gripper range
    cal = {j: {"id": i, "drive_mode": int(j == "elbow_flex"), "homing_offset": 0, "range_min": 1000, "range_max": 3000}
           for i, j in enumerate(U.JOINTS)}
    (tmp_path / "cal.json").write_text(json.dumps(cal))
    scale = U.degrees_per_range_unit(tmp_path / "cal.json")
    np.testing.assert_allclose(scale, [2000 * 1.8 / 4095] * 2 + [-2000 * 1.8 / 4095] + [2000 * 1.8 / 4095] * 2 + [1])
    x = np.array([[50.0, -100, 100, 0, 25, 80]])
    np.testing.assert_allclose(U.from_degrees(U.to_degrees(x, "range_m100_100", scale), "range_m100_100", scale), x,
                               rtol=1e-6)
    np.testing.assert_allclose(U.degrees_per_range_unit("")[:5], (JOINT_LIMITS_LEROBOT[:5, 1] - JOINT_LIMITS_LEROBOT[:5, 0]) / 200)
    with pytest.raises(LeRobotDatasetError, match=r"gripper values span \[-5, 80\]"):
        U.detect_units(np.array([[0, 0, 0, 0, 0, -5.0], [0, 0, 0, 0, 0, 80]]), "x")
    with pytest.raises(LeRobotDatasetError, match="motor 'shoulder_pan' needs numeric 'range_min' < 'range_max'"):
        (tmp_path / "bad.json").write_text(json.dumps({"shoulder_pan": {"range_min": 5, "range_max": 5}}))
        U.degrees_per_range_unit(tmp_path / "bad.json")
    np.testing.assert_array_equal(U.joint_order(["gripper.pos"] + [f"{j}.pos" for j in U.JOINTS[:5]], "x"), [1, 2, 3, 4, 5, 0])


def test_frame_cache_is_reused_keyed_and_never_partial(data, tmp_path, monkeypatch):
    root = _copy(data["v3"], tmp_path, "v3")
    cache = tmp_path / "cache"
    real = V._decode_clip
    calls = []

    def crash_on_fourth(*args):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt("killed mid-decode")
        return real(*args)

    monkeypatch.setattr(V, "_decode_clip", crash_on_fourth)
    with pytest.raises(KeyboardInterrupt):
        _load(root, tmp_path, image_size=S)
    entries = sorted(cache.rglob("*.npy"))
    assert len(entries) == 3 and not [p for p in cache.rglob("*") if p.name.endswith(".tmp")]
    monkeypatch.setattr(V, "_decode_clip", real)
    first = _load(root, tmp_path, image_size=S)
    assert len(sorted(cache.rglob("*.npy"))) == 9

    def no_decode(*args):
        raise AssertionError("decoded although cached")

    monkeypatch.setattr(V, "_decode_file", no_decode)
    again = _load(root, tmp_path, image_size=S)
    for name in first:
        np.testing.assert_array_equal(again[name]["image"], first[name]["image"])
    assert isinstance(V._open_entry(entries[0]), np.memmap)
    video = root / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4"
    os.utime(video, ns=(video.stat().st_atime_ns, video.stat().st_mtime_ns + 10**9))  # the source changed
    with pytest.raises(AssertionError, match="decoded although cached"):
        _load(root, tmp_path, image_size=S)
    with pytest.raises(AssertionError, match="decoded although cached"):
        _load(root, tmp_path, image_size=16)  # another resize is another key


@pytest.mark.parametrize("case, match", [
    ("no_root", r"meta/info.json: not found \(the directory does not exist\)"),
    ("version", r"field 'codebase_version' is 'v9.9'; this reader understands \['v2.0', 'v2.1', 'v3.0'\]"),
    ("no_action", r"info.json: feature 'action' is missing"),
    ("state_shape", r"features\['observation.state'\] has shape \[7\], expected \[6\]"),
    ("state_names", r"'names' .* are not the six SO-101 joints"),
    ("total", r"'total_episodes' is 10, but the episode metadata lists 9 episodes"),
    ("no_data", r"data/chunk-000/file-001.parquet: data file not found"),
    ("short", r"episodes/chunk-000/file-000.parquet: episode 1 \(task 'pick_a'\) has 9 frames, fewer than one action "
              r"chunk \(model.horizon=10\)"),
    ("video", r"file-000.mp4: cannot decode the video of observation.images.front of episode 0"),
    ("no_video", r"file-002.mp4: video file of observation.images.front of episode 4 not found"),
    ("camera", r"data.camera='wrist': no feature 'observation.images.wrist'"),
    ("no_tasks", r"meta/tasks.parquet: task table not found"),
    ("v21_episodes", r"meta/episodes.jsonl: line 2: not valid JSON"),
])
def test_malformed_datasets_name_file_and_field(data, tmp_path, case, match):
    root = _copy(data["v21" if case.startswith("v21") else "v3"], tmp_path)
    kw = {"image_size": S}
    if case == "no_root":
        root = tmp_path / "missing"
    elif case == "version":
        _edit_info(root, lambda i: i.update(codebase_version="v9.9"))
    elif case == "no_action":
        _edit_info(root, lambda i: i["features"].pop("action"))
    elif case == "state_shape":
        _edit_info(root, lambda i: i["features"]["observation.state"].update(shape=[7]))
    elif case == "state_names":
        _edit_info(root, lambda i: i["features"]["observation.state"].update(names=[f"j{k}" for k in range(6)]))
    elif case == "total":
        _edit_info(root, lambda i: i.update(total_episodes=10))
    elif case == "no_data":
        (root / "data" / "chunk-000" / "file-001.parquet").unlink()
    elif case == "short":
        kw["min_length"] = 10
    elif case == "video":
        (root / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4").write_bytes(b"\0" * 999)
    elif case == "no_video":
        (root / "videos" / "observation.images.front" / "chunk-000" / "file-002.mp4").unlink()
    elif case == "camera":
        kw["camera"] = "wrist"
    elif case == "no_tasks":
        (root / "meta" / "tasks.parquet").unlink()
    elif case == "v21_episodes":
        path = root / "meta" / "episodes.jsonl"
        lines = path.read_text().splitlines()
        path.write_text("\n".join([lines[0], lines[1][:-3]] + lines[2:]))
    with pytest.raises(LeRobotDatasetError, match=match):
        _load(root, tmp_path, **kw)


def test_writer_is_atomic_and_refuses_to_clobber(data, tmp_path):
    from tpflow_jax.cli import main

    spec = Spec(10, "so101_follower", U.FEATURE_NAMES, U.FEATURE_NAMES, {})
    good = Episode("task", np.zeros((3, 6), np.float32), np.zeros((3, 6), np.float32), {})

    def failing():
        yield good
        raise RuntimeError("generator died")

    with pytest.raises(RuntimeError, match="generator died"):
        write_lerobot(tmp_path / "out", spec, failing())
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing half-written stays
    with pytest.raises(LeRobotDatasetError, match=r"episode 1: action has shape \(3, 5\), expected \(L >= 1, 6\)"):
        write_lerobot(tmp_path / "out", spec, [good, Episode("t", good.state, good.action[:, :5], {})])
    write_lerobot(tmp_path / "out", spec, [good])
    with pytest.raises(LeRobotDatasetError, match="already holds a LeRobotDataset; pass overwrite"):
        write_lerobot(tmp_path / "out", spec, [good])
    assert write_lerobot(tmp_path / "out", spec, [good, good], overwrite=True)["episodes"] == 2
    assert open_dataset(tmp_path / "out").info["total_episodes"] == 2
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(LeRobotDatasetError, match="is not a LeRobotDataset .* refusing to replace it"):
        write_lerobot(tmp_path / "foreign", spec, [good], overwrite=True)
    _write_sim(tmp_path / "ee", action_mode="ee")
    with pytest.raises(LeRobotDatasetError, match=r"meta.action_mode='ee': .*--action-mode joint"):
        convert_sim_demos(tmp_path / "ee", tmp_path / "ee_out")
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        assert main(["convert", "--in", str(data["sim"]), "--out", str(tmp_path / "cli"), "--split", "target"]) == 0
        assert main(["convert", "--in", str(data["sim"]), "--out", str(tmp_path / "cli")]) == 2
    assert "already holds a LeRobotDataset" in err.getvalue()
    assert sorted(_load(tmp_path / "cli", tmp_path)) == ["push"]
    with pytest.raises(DatasetError, match="no dataset.json"):
        convert_sim_demos(tmp_path / "nowhere", tmp_path / "x")


def test_trainer_source_and_normaliser(data, tmp_path):
    """data.source=lerobot feeds DemoSource (whose normaliser train.py stores in every checkpoint, as for
    the sim source). Training itself is not run here: a new compile of the tiny model costs ~30 s CPU."""
    from tpflow_jax.data.sources import make_source

    cfg = get_config("tiny", ["data.source=lerobot", f"data.root={data['v3']}", f"data.cache_dir={tmp_path / 'c'}",
                              "model.obs.state_dim=6", "model.action_dim=6", "model.max_shots=1", "eval.shots=1",
                              "train.num_tasks=2"])
    source = make_source(cfg)
    assert source.sampler.names == ["pick_a", "pick_b", "push"]
    batch = source.next()
    assert batch["query"]["actions"].shape == (2, 2, 8, 6) and batch["support_a"]["image"].shape == (
        2, 1, cfg.model.tokens_per_demo, S, S, 3)  # support frames subsampled to T' on the host
    ref = load_lerobot(data["v3"], progress=False)
    frames = np.concatenate([t["actions"][i, :n] for t in ref.values() for i, n in enumerate(t["lengths"])])
    np.testing.assert_allclose(source.normalizer["action_mean"], frames.mean(0), rtol=1e-5)
    np.testing.assert_allclose(source.normalizer["action_std"], frames.std(0), rtol=1e-4)
    with pytest.raises(ValueError, match=r"data.root='': data.source='lerobot' needs one or more LeRobotDataset roots"):
        make_source(get_config("tiny", ["data.source=lerobot"]))
    lerobot_cfg = get_config("tpflow_lerobot", [f"data.root={data['v3']}"])
    assert (lerobot_cfg.model.obs.state_dim, lerobot_cfg.model.action_dim, lerobot_cfg.data.source) == (6, 6, "lerobot")


def _lerobot_frames(demos: dict, joint_units: str) -> dict:
    """What LeRobot should return per frame, in dataset order (tasks by name, episodes in order)."""
    scale, out = U.degrees_per_range_unit(""), {k: [] for k in ("state", "action", "episode", "frame", "task", "image")}
    episodes = [(demos[name], i) for name in sorted(demos) for i in range(len(demos[name]["lengths"]))]
    for episode_index, (d, i) in enumerate(episodes):
        n = d["lengths"][i]
        out["state"].append(U.from_degrees(sim_state_to_lerobot(d["state"][i, :n]), joint_units, scale))
        out["action"].append(U.from_degrees(d["actions"][i, :n], joint_units, scale))
        out["episode"].append(np.full(n, episode_index))
        out["frame"].append(np.arange(n))
        out["task"] += [d["instruction"]] * n
        out["image"].append(d["image"][i, :n])
    return {k: v if k == "task" else np.concatenate(v) for k, v in out.items()}


def _lerobot_dataset(root, **kw):
    """LeRobot's LeRobotDataset on a local root with the Hugging Face Hub switched off, so that a
    dataset LeRobot found incomplete fails instead of being fetched."""
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    hub = pytest.importorskip("huggingface_hub.constants")
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        mp.setattr(hub, "HF_HUB_OFFLINE", True)
        warnings.simplefilter("ignore")
        ds = lerobot_dataset.LeRobotDataset("local/tpflow_sim", root=root, **kw)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before  # read, nothing written
    return ds


def _assert_lerobot_reads(ds, want: dict) -> None:
    """Every frame LeRobot returns: state and action (bit-identical), indices, timestamp, task, the
    decoded video frame (within codec error)."""
    assert (len(ds), ds.num_episodes, ds.fps, ds.meta.video_keys) == (3 * sum(LENGTHS), 9, 10, ["observation.images.front"])
    for idx in range(len(ds)):
        item = ds[idx]
        np.testing.assert_array_equal(np.asarray(item["observation.state"]), want["state"][idx])
        np.testing.assert_array_equal(np.asarray(item["action"]), want["action"][idx])
        got = [int(item[k]) for k in ("index", "episode_index", "frame_index")]
        assert got == [idx, want["episode"][idx], want["frame"][idx]] and item["task"] == want["task"][idx]
        assert float(item["timestamp"]) == pytest.approx(want["frame"][idx] / 10)
        image = np.asarray(item["observation.images.front"])  # (3, S, S) float in [0, 1]
        assert image.shape == (3, S, S)
        err = np.abs(image.transpose(1, 2, 0) * 255 - want["image"][idx])
        assert err.mean() < 3 and err.max() < 40, (idx, err.mean(), err.max())


def test_lerobot_package_loads_our_v3_dataset(data):
    """Optional (skipped without `lerobot`): LeRobot's own LeRobotDataset reads our v3.0 output, frame
    by frame (episodes packed 2 per file: video offsets), its stats, and action chunks across episode
    ends (delta_timestamps, padding)."""
    ds = _lerobot_dataset(data["v3"])
    want = _lerobot_frames(data["demos"], "degrees")
    _assert_lerobot_reads(ds, want)
    horizon = 4
    ds = _lerobot_dataset(data["v3"], delta_timestamps={"action": [k / 10 for k in range(horizon)]})
    np.testing.assert_allclose(np.asarray(ds.meta.stats["action"]["mean"]), want["action"].mean(0), rtol=1e-5)
    assert np.asarray(ds.meta.stats["observation.images.front"]["mean"]).shape == (3, 1, 1)
    for idx in (0, LENGTHS[0] - 2, len(ds) - 1):  # inside an episode, 2 frames before its end, the last frame
        end = np.flatnonzero(want["episode"] == want["episode"][idx])[-1]
        steps = np.minimum(idx + np.arange(horizon), end)
        item = ds[idx]
        np.testing.assert_array_equal(np.asarray(item["action"]), want["action"][steps])
        np.testing.assert_array_equal(np.asarray(item["action_is_pad"]), idx + np.arange(horizon) > end)


def test_lerobot_package_on_our_v21_dataset(data, tmp_path):
    """Optional: LeRobot releases reading codebase v3.0 refuse v2.1 and point to their converter; our
    v2.1 output converts with it (locally, no hub) and then reads frame by frame."""
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    if lerobot_dataset.CODEBASE_VERSION != "v3.0":
        pytest.skip(f"lerobot reads codebase {lerobot_dataset.CODEBASE_VERSION}; this test knows v3.0 releases")
    compat = pytest.importorskip("lerobot.datasets.backward_compatibility")
    with pytest.raises(compat.BackwardCompatibilityError, match="convert_dataset_v21_to_v30"):
        _lerobot_dataset(data["v21"])
    converter = pytest.importorskip("lerobot.datasets.v30.convert_dataset_v21_to_v30")
    root = _copy(data["v21"], tmp_path, "tpflow_sim")
    with contextlib.redirect_stdout(io.StringIO()):
        converter.convert_dataset("tpflow_sim", root=tmp_path, push_to_hub=False, force_conversion=True)
    _assert_lerobot_reads(_lerobot_dataset(root), _lerobot_frames(data["demos"], "range_m100_100"))


def test_sim_gripper_reading_past_the_closed_stop_is_clipped_to_lerobots_range():
    """A squeezing jaw reads slightly below 0 in the simulator; LeRobot's gripper is 0..100 (RANGE_0_100)."""
    state = np.zeros((3, 10), np.float32)
    state[:, 5] = [-0.0003, 0.5, 1.0002]
    assert sim_state_to_lerobot(state)[:, 5].tolist() == [0.0, 50.0, 100.0]
