"""How many contact pairs the expert's episodes touch at once: the budget for MJX's `max_geom_pairs`.

    python bench/contact_budget.py [--suite all] [--episodes 8] [--out FILE]

MJX evaluates every contact pair of the scene at every physics step, parked objects' pairs too.
With the custom numeric `max_geom_pairs` = k (envs/so101/tabletop.xml), it evaluates, per group of
pairs with the same geom types, only the k pairs whose bounding spheres are closest
(`|p1 - p2| - r1 - r2`). That is exact as long as every pair in contact is among those k.

This runs the expert on the C engine (which checks every pair) over `episodes` episodes of each
task of the suite, and as many of the language-only expert (which guesses the hidden parameters,
so it also goes where the task is not). At every physics step it ranks each pair in contact within
its group the way MJX does. Per task and group it reports the largest number of pairs in contact at once and the
smallest k that would have kept them all ("k_needed"); a k below the suite's k_needed drops a
contact that the full scene has.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import mujoco
import numpy as np


class ContactLog:
    """Per physics step of every C-engine episode: the MJX group rank of each pair in contact."""

    def __init__(self, model: mujoco.MjModel):
        from mujoco.mjx._src import collision_driver

        self.groups, self.pair_group, self.k_needed, self.in_contact = [], {}, {}, {}
        for key, pairs in collision_driver._geom_groups(model).items():
            g = len(self.groups)
            name = "-".join(mujoco.mjtGeom(t).name.removeprefix("mjGEOM_").lower() for t in key.types)
            culled = not {int(t) for t in key.types} & {int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD)}
            geoms = np.array([p[:2] for p in pairs], int)
            self.groups.append({"name": name, "pairs": len(pairs), "culled": culled, "geoms": geoms})
            for i, (a, b) in enumerate(geoms):
                self.pair_group[(min(a, b), max(a, b))] = (g, i)
        self.rbound = model.geom_rbound.copy()
        self.reset()

    def reset(self) -> None:
        self.k_needed = np.zeros(len(self.groups), int)
        self.in_contact = np.zeros(len(self.groups), int)

    def record(self, d: mujoco.MjData) -> None:
        if d.ncon == 0:
            return
        touching: dict[int, set] = {}
        for g1, g2 in zip(d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]):
            g, i = self.pair_group[(min(g1, g2), max(g1, g2))]
            touching.setdefault(g, set()).add(i)
        for g, idx in touching.items():
            self.in_contact[g] = max(self.in_contact[g], len(idx))
            geoms = self.groups[g]["geoms"]
            dist = np.linalg.norm(d.geom_xpos[geoms[:, 0]] - d.geom_xpos[geoms[:, 1]], axis=-1) - self.rbound[geoms].sum(-1)
            order = np.argsort(dist, kind="stable")
            rank = np.empty(len(order), int)
            rank[order] = np.arange(len(order))
            self.k_needed[g] = max(self.k_needed[g], int(rank[list(idx)].max()) + 1)


class _LoggingMujoco:
    """`mujoco` as envs/host.py sees it, with mj_step recording each stepped MjData's contacts."""

    def __init__(self, log: ContactLog):
        self._log = log

    def __getattr__(self, name):
        return getattr(mujoco, name)

    def mj_step(self, m, d):
        mujoco.mj_step(m, d)
        self._log.record(d)


def main(argv=None) -> int:
    import envs.host
    from envs.demos import batch_seed, run_batch, suite_tasks
    from envs.scene import SCENE
    from envs.sim import EnvConfig
    from tpflow_jax.benchmarks import common
    from tpflow_jax.io import atomic_write_text

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="all")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes={args.episodes}: expected >= 1")
    try:
        names = suite_tasks(args.suite)
    except ValueError as e:
        p.error(f"--suite={args.suite!r}: {e}")
    log = ContactLog(mujoco.MjModel.from_xml_path(SCENE.xml_path))
    envs.host.mujoco = _LoggingMujoco(log)
    rows, t0 = [], time.perf_counter()
    for name in names:
        log.reset()
        lang = np.arange(2 * args.episodes) >= args.episodes  # as many language-only (guessing) episodes
        rec = run_batch(EnvConfig(), [name] * (2 * args.episodes), batch_seed(0, f"contact_budget/{name}"),
                        language_only=lang)
        rows.append({"task": name, "expert_sr": float(np.mean(rec["success"][~lang])),
                     "language_only_sr": float(np.mean(rec["success"][lang])),
                     "in_contact": dict(zip([g["name"] for g in log.groups], log.in_contact.tolist())),
                     "k_needed": dict(zip([g["name"] for g in log.groups], log.k_needed.tolist()))})
        print(f"{name:44s} SR {rows[-1]['expert_sr']:.2f}  in contact {rows[-1]['in_contact']}  "
              f"k needed {rows[-1]['k_needed']}", flush=True)
    groups = [{k: v for k, v in g.items() if k != "geoms"} for g in log.groups]
    for g in groups:
        g["k_needed"] = max(r["k_needed"][g["name"]] for r in rows)
        g["in_contact"] = max(r["in_contact"][g["name"]] for r in rows)
    print("suite:", json.dumps(groups))
    if args.out is not None:
        out = common.run_header("contact_budget", suite=args.suite, episodes=args.episodes) | {
            "groups": groups, "tasks": rows, "wall_s": round(time.perf_counter() - t0, 1)}
        atomic_write_text(args.out, json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
