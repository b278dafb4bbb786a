"""Orbax checkpoints of a training run: the train state plus a JSON item with the config,
the data-stream state and normalisation statistics.

Layout: WORKDIR/checkpoints/<step>/{state,meta}. Orbax writes each step into a temporary
directory and renames it when complete, so a process killed mid-save leaves the previous
steps intact; unfinished temporaries are removed when the manager next opens the directory.
"""
from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from configs.serialize import config_from_dict, config_to_dict, diff_fields, with_defaults


# Orbax (0.12) writes every step into "<step>.orbax-checkpoint-tmp-<time>", writes commit_success.txt
# into it, then renames it to "<step>"; a finished step directory always holds the commit file.
TMP_SUFFIX = ".orbax-checkpoint-tmp"
COMMIT_FILE = "commit_success.txt"


def tree_digest(tree) -> str:
    """SHA-256 over every leaf's shape, dtype and bytes: equal digests mean bit-identical trees
    (on whatever devices, however sharded)."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for x in jax.tree.leaves(jax.device_get(tree)):
        x = np.ascontiguousarray(np.asarray(x))
        h.update(f"{x.shape}{x.dtype}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


# Orbax WARNINGs about what is asked for: "Given directory is read only=..." every time a manager opens a run
# read-only (every evaluation does, several times), and "Metadata file does not exist: .../state/..." when one
# item of a step is read on its own (orbax keeps that metadata at the step level); both lines are dropped.
ORBAX_NOTICES = ("Given directory is read only", "Metadata file does not exist")


class _DropOrbaxNotices(logging.Filter):
    def filter(self, record):
        return not str(record.msg).startswith(ORBAX_NOTICES)


@contextlib.contextmanager
def without_orbax_notices():
    logger, drop = logging.getLogger("absl"), _DropOrbaxNotices()
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def checkpoint_dir(workdir: str | Path) -> Path:
    return Path(workdir).absolute() / "checkpoints"


class RunCheckpoints:
    """CheckpointManager over WORKDIR/checkpoints keeping the newest `keep` steps.

    create=False opens an existing run read-only: it never deletes steps or the unfinished
    temporaries of a save that another process (a live trainer) may still be writing.
    """

    def __init__(self, workdir: str | Path, keep: int = 3, create: bool = True):
        if create:
            options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, cleanup_tmp_directories=True,
                                                   enable_async_checkpointing=False)
        else:
            # save_interval_steps=0: a read-only manager saves nothing (orbax warns when it has to set it)
            options = ocp.CheckpointManagerOptions(read_only=True, create=False, save_interval_steps=0,
                                                   enable_async_checkpointing=False)
        self.directory = checkpoint_dir(workdir)
        with without_orbax_notices():
            self.manager = ocp.CheckpointManager(self.directory, options=options)

    def all_steps(self) -> list[int]:
        """Committed steps only: a numeric directory without the commit file is not a checkpoint."""
        return sorted(s for s in self.manager.all_steps() if (self.directory / str(s) / COMMIT_FILE).exists())

    def latest_step(self) -> int | None:
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, step: int, state, meta: dict) -> None:
        self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                        meta=ocp.args.JsonSave(meta)))
        self.manager.wait_until_finished()

    def read_meta(self, step: int) -> dict:
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore(self, step: int, abstract_state) -> tuple:
        """(state, meta); abstract_state: ShapeDtypeStructs with the shardings of the current mesh."""
        step_dir = self.directory / str(step)
        if not (step_dir / "state").is_dir():
            found = sorted(p.name for p in step_dir.iterdir()) if step_dir.is_dir() else []
            raise ValueError(f"checkpoint {step_dir}: no 'state' item (found {found}); expected a step written by "
                             "tpflow-jax train (state and meta)")
        with without_orbax_notices():
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()))
        return out["state"], out["meta"]

    def close(self) -> None:
        self.manager.close()


def resolve_checkpoint(path: str | Path) -> tuple[Path, int]:
    """A training work dir (its latest checkpoint) or one step directory -> (workdir, step).

    Raises ValueError for a missing directory, one with no finished checkpoint, or a partial step.
    """
    path = Path(path).absolute()
    if not path.exists():
        raise ValueError(f"checkpoint path {path} does not exist")
    if path.parent.name == "checkpoints" and TMP_SUFFIX in path.name:
        raise ValueError(f"checkpoint {path} is partial or unfinished (an orbax temporary of an interrupted save)")
    if path.name.isdigit() and path.parent.name == "checkpoints":
        workdir, step = path.parent.parent, int(path.name)
        if step not in RunCheckpoints(workdir, create=False).all_steps():
            raise ValueError(f"checkpoint {path} is partial or unfinished (no committed orbax checkpoint)")
        return workdir, step
    if not checkpoint_dir(path).is_dir():
        raise ValueError(f"{path} is not a training work dir: no checkpoints/ directory inside")
    step = RunCheckpoints(path, create=False).latest_step()
    if step is None:
        raise ValueError(f"{checkpoint_dir(path)} holds no finished checkpoint (a save may have been interrupted)")
    return path, step


def load_meta(path: str | Path) -> tuple[dict, Path, int]:
    workdir, step = resolve_checkpoint(path)
    return RunCheckpoints(workdir, create=False).read_meta(step), workdir, step


# model fields that change how the model is computed, not its parameters: a run may resume with another value
NOT_ARCHITECTURE = ("model.obs.image_chunk",)


def check_architecture(saved_config: dict, cfg) -> None:
    """Refuse a checkpoint whose model section differs from cfg.model, naming every differing field
    (a field the checkpoint predates counts as config_from_dict fills it in; NOT_ARCHITECTURE's may differ)."""
    diffs = diff_fields(with_defaults(saved_config)["model"], config_to_dict(cfg)["model"], prefix="model.")
    diffs = [d for d in diffs if d.split(":")[0] not in NOT_ARCHITECTURE]
    if diffs:
        raise ValueError("checkpoint was written for another architecture; differing fields "
                         "(checkpoint != config): " + "; ".join(diffs))


def config_of(meta: dict):
    return config_from_dict(meta["config"])


def abstract_like(tree, shardings):
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def load_trained(path: str | Path, use_ema: bool = True):
    """(cfg, params, normalizer, step) from a work dir (latest step) or a step directory.

    Restores on the current default device whatever device count wrote the checkpoint.
    """
    from tpflow_jax.data.sources import normalizer_from_json
    from tpflow_jax.train import abstract_state

    meta, workdir, step = load_meta(path)
    cfg = config_of(meta)
    abstract = abstract_state(cfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    state, _ = RunCheckpoints(workdir, create=False).restore(
        step, abstract_like(abstract, jax.tree.map(lambda _: device, abstract)))
    params = state.ema_params if (use_ema and state.ema_params is not None) else state.params
    return cfg, params, normalizer_from_json(meta.get("normalizer")), step
