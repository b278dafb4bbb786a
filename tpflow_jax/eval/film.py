"""The rollout frame grid: real evaluation episodes re-run on the host engine with their geometry
recorded, rendered with envs/render.py at a few times of the episode."""
from __future__ import annotations

import jax
import numpy as np

from tpflow_jax.eval import loop, suites
from tpflow_jax.eval.plan import batch_of

FILM_SIZE = 96
FILM_COLUMNS = ("start", "1/3", "2/3", "end")


def film(cells, ep, caches, params, cfg, env, policy, exec_steps, film_k, batch: int) -> dict | None:
    """Rollout frames (tasks x FILM_COLUMNS) of the first query episode of each target task's main cell
    at K = film_k, seed 0: re-run on the host engine (a batch of `batch` rows, the filmed ones first,
    so a host evaluation reuses its compiled batch) with the geometry recorded, rendered at FILM_SIZE."""
    from envs.render import RenderSpec, render
    from envs.sim import jittered_light

    picks = [i for i, c in enumerate(cells) if c.condition == "main" and c.k == film_k and c.seed == 0
             and suites.diagnostic_base(c.task) is None]
    if not picks:
        return None
    n = len(picks)
    rows = np.array([int(np.flatnonzero(ep["cell"] == i)[0]) for i in picks])
    rows = np.concatenate([rows, np.repeat(rows[:1], max(batch, n) - n)])
    rec = loop.rollout_host(loop.host_env(env, rows.size), jax.jit(policy), params, caches, batch_of(ep, rows),
                            int(ep["horizon"][rows].max()), exec_steps, cfg, film=tuple(range(n)))
    spec = RenderSpec.from_model(env.mj_model, camera=env.config.camera, height=FILM_SIZE, width=FILM_SIZE)
    draw = jax.jit(lambda xp, xm, cp, cm, rgba, size, light: render(spec, xp, xm, cp, cm, rgba, size,
                                                                    jittered_light(light))["rgb"])
    cam, f = spec.camera_id, rec["film"]
    frames, steps = [], []
    for j in range(n):
        cols = np.round(np.linspace(0, int(rec["active"][j].sum()), len(FILM_COLUMNS))).astype(int)
        dr = jax.tree.map(lambda x: x[j], rec["film_dr"])
        frames.append([np.asarray(draw(f["geom_xpos"][j, t], f["geom_xmat"][j, t], f["cam_xpos"][j, t, cam],
                                       f["cam_xmat"][j, t, cam], dr["geom_rgba"], dr["geom_size"], dr["light"]))
                       for t in cols])
        steps.append(cols)
    return {"frames": np.asarray(frames, np.uint8), "tasks": np.array([cells[i].task for i in picks]),
            "steps": np.asarray(steps), "success": rec["success"][:n], "episode_steps": rec["active"][:n].sum(1),
            "columns": np.array(FILM_COLUMNS), "rows": rows[:n]}
