"""The plan of an evaluation: cells (one support set and its query episodes), their support demos,
and the flat per-episode arrays cut into rollout batches."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from tpflow_jax.eval import suites
from tpflow_jax.eval import support as sup

BUMP_STEP, BUMP_SPEED = 8, 0.7  # as the source `correction` tasks (envs.tasks.bumped)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One support set (task, K, eval seed, condition) and its query episodes."""

    task: str
    condition: str  # main | clean | bumped
    k: int
    seed: int

    @property
    def query_task(self) -> str:
        return suites.query_task(self.task)


def quality_k(shots) -> int:
    """The K of the action-quality, contact-recovery and probe measurements: 4 as in the paper if run."""
    return 4 if 4 in shots else max([k for k in shots if k <= 4] or shots)


def plan_cells(names, shots, seeds: int, kq: int) -> list[Cell]:
    """main cells for every task, seed and K; clean cells for diagnostics; bumped cells at kq for tasks
    with a manipulated object (see tpflow_jax/eval/runner.py)."""
    from envs.tasks import get_task

    cells = []
    for seed in range(seeds):
        for name in names:
            diag = suites.diagnostic_base(name) is not None
            for k in shots:
                cells.append(Cell(name, "main", k, seed))
                if diag:
                    cells.append(Cell(name, "clean", k, seed))
            if not diag and bool(np.asarray(get_task(name).obj_active).any()):
                cells.append(Cell(name, "bumped", kq, seed))
    return cells


def cell_demos(cell: Cell, pools: dict, failed: dict, env_cfg) -> dict:
    """The raw (unnormalised) K demos of a cell's support set."""
    from envs.perturb import POST_HOC, degrade_support
    from envs.tasks import get_spec

    perturbation = get_spec(cell.task).perturbation if cell.condition == "main" else "none"
    source = cell.task if perturbation not in ("none",) + POST_HOC else cell.query_task
    demos = pools[source]
    idx = sup.permutation(cell.seed, source, len(demos["lengths"]))[: cell.k]
    chosen = sup.select(demos, idx)
    if perturbation in POST_HOC:
        rng = np.random.default_rng([cell.seed, cell.k, 17])
        chosen = degrade_support(chosen, perturbation, rng, failed=failed.get(cell.task))
    return chosen


def episodes(cells: list[Cell], queries: int, tokens: dict) -> dict:
    """Flat per-episode arrays of all cells: keys, noise keys, cell index, query task, text tokens."""
    from envs.tasks import get_task

    seeds = {}
    for c in cells:
        seeds.setdefault((c.query_task, c.seed), sup.query_seeds(c.seed, c.query_task, queries))
    ep_seed = np.concatenate([seeds[(c.query_task, c.seed)] for c in cells])
    keys, noise = sup.episode_keys(ep_seed)
    cell = np.repeat(np.arange(len(cells)), queries)
    horizon = {c.query_task: int(get_task(c.query_task).max_steps) for c in cells}
    return {"seed": ep_seed, "keys": keys, "noise_keys": noise, "cell": cell,
            "task": [cells[i].query_task for i in cell], "bumped": np.array([cells[i].condition == "bumped" for i in cell]),
            "text": np.stack([tokens[cells[i].task] for i in cell]),
            "horizon": np.array([horizon[cells[i].query_task] for i in cell], np.int32), "query_seeds": seeds}


def stack_tasks(names, bumped):
    """The Tasks of episodes (leading axis B); bumped (B,) bool: the object knocked at BUMP_STEP."""
    from envs.tasks import get_task
    from envs.task import stack

    built = {n: get_task(n) for n in dict.fromkeys(names)}
    tasks = [built[n].replace(bump_step=np.int32(BUMP_STEP), bump_speed=np.float32(BUMP_SPEED)) if b else built[n]
             for n, b in zip(names, bumped)]
    return stack(tasks)


def batch_of(ep: dict, rows: np.ndarray) -> dict:
    """The rollout inputs of episodes `rows` (loop.rollout_host / make_mjx_rollout)."""
    return {"keys": jnp.asarray(ep["keys"][rows]), "noise_keys": jnp.asarray(ep["noise_keys"][rows]),
            "set_index": jnp.asarray(ep["cell"][rows], jnp.int32), "text": jnp.asarray(ep["text"][rows]),
            "tasks": stack_tasks([ep["task"][i] for i in rows], ep["bumped"][rows])}


def batches(rows: np.ndarray, batch_size: int, multiple: int = 1) -> list[tuple[np.ndarray, int]]:
    """(rows padded to the batch size, real count) per batch of the given row order. The fewest
    batches of at most batch_size rows, all of one size (a multiple of `multiple`, the devices a
    batch is split over), so that one compiled rollout serves them all: 3168 rows at 2048 are two
    batches of 1584, not 2048 and 1120."""
    count = max(1, -(-rows.size // batch_size))  # ceil divisions throughout
    per_batch = -(-rows.size // count)
    b = -(-per_batch // multiple) * multiple
    return [(np.concatenate([rows[i:i + b], np.repeat(rows[i:i + 1], b - rows[i:i + b].size)]), rows[i:i + b].size)
            for i in range(0, rows.size, b)]
