"""Support-set perturbations of the diagnostic tasks (the paper's robustness diagnostics).

A diagnostic task's queries are its base task; only its support demonstrations are degraded.
Some degradations change how the demonstrations are recorded (`support_task`: a distractor in the
scene, a shifted object pose, a shifted press point); the others act on recorded demonstrations
(`degrade_support`: eight-frame subsampling, a failed demo swapped in, an occluded patch).
"""
from __future__ import annotations

import numpy as np

from envs.scene import FIXTURES, OBJECTS
from envs.tasks import get_spec

POSE_SHIFT = 0.03  # m: the support demos' objects start this far (+y) from the query distribution
PRESS_SHIFT = 0.015  # m: the support demos press this far from the true press point
SUBSAMPLE_FRAMES = 8
OCCLUSION_FRAC = 0.2  # side of the occluding square, fraction of the image side
RECORDED = ("clutter", "pose_shift", "shifted_press")
POST_HOC = ("subsample8", "failed_demo", "occlusion")


def support_task(name: str):
    """The Task whose expert rollouts are the support demonstrations of task `name`."""
    spec = get_spec(name)
    task = spec.build()
    p = spec.perturbation
    if p == "clutter":  # a distractor cube the demonstrator ignores
        b = OBJECTS.index("cube_b")
        active = np.array(task.obj_active).copy()
        lo, hi = np.array(task.obj_lo), np.array(task.obj_hi)
        active[b] = True
        lo[b], hi[b] = (0.25, -0.06, -0.6), (0.27, 0.06, 0.6)
        return task.replace(obj_active=active, obj_lo=lo, obj_hi=hi)
    if p == "pose_shift":
        shift = np.array([0.0, POSE_SHIFT, 0.0], np.float32)
        i = int(task.target_obj)
        lo, hi = np.array(task.obj_lo), np.array(task.obj_hi)
        lo[i] += shift
        hi[i] += shift
        return task.replace(obj_lo=lo, obj_hi=hi)
    if p == "shifted_press":  # press waypoints moved along the stapler arm
        prog = task.program
        off = np.array(prog.offset).copy()
        pressing = np.array(prog.anchor) >= len(OBJECTS) + len(FIXTURES)
        off[pressing, 0] += PRESS_SHIFT
        return task.replace(program=prog.replace(offset=off))
    return task


def degrade_support(demos: dict, perturbation: str, rng: np.random.Generator, failed: dict | None = None) -> dict:
    """Apply a post-hoc perturbation to support demos {"state" (K, T, ...), "actions", "lengths", ["image"]}.

    subsample8: keep 8 evenly spaced frames of each demo. failed_demo: replace demo 0 with the first
    demo of `failed` (required; e.g. a failed language-only rollout). occlusion: a black square of
    OCCLUSION_FRAC of the side at a random place in every frame of one random demo.
    Other perturbations (and "none") return the demos unchanged.
    """
    out = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in demos.items()}
    if perturbation == "subsample8":
        frames = [k for k in ("state", "actions", "image", "phase") if k in out]
        t = out["state"].shape[1]
        new = {k: np.zeros((out[k].shape[0], SUBSAMPLE_FRAMES) + out[k].shape[2:], out[k].dtype) for k in frames}
        for i, n in enumerate(out["lengths"]):
            idx = np.round(np.linspace(0, max(int(n), 1) - 1, SUBSAMPLE_FRAMES)).astype(int)
            for k in frames:
                new[k][i] = out[k][i, np.minimum(idx, t - 1)]
        out.update(new)
        out["lengths"] = np.minimum(out["lengths"], SUBSAMPLE_FRAMES).astype(np.int32)
    elif perturbation == "failed_demo":
        if failed is None:
            raise ValueError("degrade_support: perturbation 'failed_demo' needs `failed` demos")
        t = out["state"].shape[1]
        for k in ("state", "actions", "image", "phase"):
            if k in out:
                src = np.asarray(failed[k][0])[:t]
                out[k][0] = 0
                out[k][0, : src.shape[0]] = src
        out["lengths"][0] = min(int(failed["lengths"][0]), t)
    elif perturbation == "occlusion" and "image" in out:
        side = out["image"].shape[2]
        w = max(1, int(round(OCCLUSION_FRAC * side)))
        i = int(rng.integers(out["image"].shape[0]))
        r, c = rng.integers(0, side - w + 1, size=2)
        out["image"][i, :, r : r + w, c : c + w] = 0
    return out
