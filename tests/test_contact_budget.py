"""MJX's pair culling in the scene (`max_geom_pairs`) against the contacts the expert's episodes touch."""
from __future__ import annotations

import json

import mujoco
import numpy as np

from envs.scene import SCENE
from tests.helpers.common import REPO, bench_module

RECORD = REPO / "bench" / "results" / "contact_budget_cpu.json"


def test_scene_culling_keeps_every_pair_the_suite_touches():
    """The committed budget was measured on this scene's pair groups, and the scene keeps at least
    the k every task needed (a new pair or task means rerunning bench/contact_budget.py)."""
    record = json.loads(RECORD.read_text())
    log = bench_module("contact_budget").ContactLog(SCENE.model)
    assert [(g["name"], g["pairs"]) for g in record["groups"]] == [(g["name"], g["pairs"]) for g in log.groups]
    assert record["suite"] == "all" and all(t["expert_sr"] >= 0.95 for t in record["tasks"])
    k = int(SCENE.model.numeric_data[SCENE.numeric_id("max_geom_pairs")])
    culled = [g for g in record["groups"] if g["culled"]]
    assert culled and all(g["k_needed"] <= k for g in culled)
    assert k < max(g["pairs"] for g in culled)  # it culls something


def test_contact_log_ranks_a_touching_pair_first():
    """cube_b resting on cube_a: one box-box pair in contact, and it is the closest of its group."""
    m = SCENE.model
    d = mujoco.MjData(m)
    a, b = (m.jnt_qposadr[m.body_jntadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)]] for n in ("cube_a", "cube_b"))
    d.qpos[a:a + 3] = [0.3, 0.0, 0.015]
    d.qpos[b:b + 3] = [0.3, 0.0, 0.0449]  # cube half height 0.015: 0.1 mm of overlap
    mujoco.mj_forward(m, d)
    log = bench_module("contact_budget").ContactLog(m)
    log.record(d)
    box = [g["name"] for g in log.groups].index("box-box")
    assert log.in_contact[box] == 1 and log.k_needed[box] == 1
    d.qpos[b:b + 3] = [0.3, 0.2, 0.015]  # apart: no box-box contact
    mujoco.mj_forward(m, d)
    log.reset()
    log.record(d)
    assert log.in_contact[box] == 0 and log.k_needed[box] == 0
    assert np.all(log.k_needed >= log.in_contact)
