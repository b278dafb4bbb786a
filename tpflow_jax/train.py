"""Episodic training: TrainState, the jitted sharded train_step, and the resumable loop.

    state, history = train(get_config("toy_tpflow"), "runs/toy")   # resumes if runs/toy has checkpoints

train_step(state, batch) -> (state, metrics) is pure: the step's RNG comes from state.rng, so a
resumed run continues the same random stream and (on CPU) reproduces the uninterrupted run
bit for bit. A non-finite loss skips the update and records the step in state.nonfinite_step;
the loop stops at the next log point with that step number, keeping the last good checkpoint.
"""
from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import flax.struct
import jax
import jax.flatten_util
import jax.numpy as jnp
import optax

from configs.schema import Config
from configs.serialize import config_to_dict, diff_fields, with_defaults
from tpflow_jax import sharding as shd
from tpflow_jax.checkpoint import RunCheckpoints, abstract_like, check_architecture
from tpflow_jax.data.sources import make_source, normalizer_from_json, normalizer_to_json
from tpflow_jax.io import atomic_write_text
from tpflow_jax.model import api
from tpflow_jax.objective import compute_loss
from tpflow_jax.progress import progress_bar

FORMAT_VERSION = 1


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32
    params: dict
    opt_state: optax.OptState
    ema_params: dict | None
    rng: jax.Array  # (2,) uint32 raw key: the stream of per-step keys
    nonfinite_step: jax.Array  # () int32, -1 until a non-finite loss appears


class NonFiniteLossError(RuntimeError):
    pass


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    t = cfg.train
    warmup = min(t.warmup_steps, max(t.steps - 1, 0))
    schedule = optax.warmup_cosine_decay_schedule(0.0, t.learning_rate, warmup, max(t.steps, warmup + 1),
                                                  end_value=0.1 * t.learning_rate)
    tx = optax.chain(optax.clip_by_global_norm(t.grad_clip), optax.adamw(schedule, weight_decay=t.weight_decay))
    return optax.flatten(tx) if t.flat_update else tx


def global_norm(cfg: Config, grads) -> jax.Array:
    """() the gradients' L2 norm: under train.flat_update over their raveled vector (the ravel the flat
    optimizer makes too), else leaf by leaf."""
    if cfg.train.flat_update:
        return jnp.linalg.norm(jax.flatten_util.ravel_pytree(grads)[0])
    return jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))


def init_state(cfg: Config) -> TrainState:
    key = jax.random.PRNGKey(cfg.train.seed)
    k_init, k_run = jax.random.split(key)
    params = api.init_params(cfg, k_init)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=make_optimizer(cfg).init(params),
                      ema_params=params if cfg.train.ema_decay > 0 else None, rng=k_run,
                      nonfinite_step=jnp.full((), -1, jnp.int32))


def train_step(cfg: Config, state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    """One AdamW step on the episodic loss; skips the update if the loss or gradients are not finite."""
    rng, step_key = jax.random.split(state.rng)
    (loss, metrics), grads = jax.value_and_grad(lambda p: compute_loss(cfg, p, batch, step_key), has_aux=True)(state.params)
    grad_norm = global_norm(cfg, grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    params, opt_state = keep(params, state.params), keep(opt_state, state.opt_state)
    ema = state.ema_params
    if ema is not None:
        d = cfg.train.ema_decay
        ema = keep(jax.tree.map(lambda e, p: d * e + (1 - d) * p, ema, params), ema)
    nonfinite = jnp.where((state.nonfinite_step < 0) & ~finite, state.step, state.nonfinite_step)
    metrics = dict(metrics, grad_norm=grad_norm)
    return TrainState(state.step + 1, params, opt_state, ema, rng, nonfinite), metrics


def compile_train_step(cfg: Config, mesh, state_sharding):
    """jit(train_step) with the state donated, batch sharded over the mesh's data axis."""
    return jax.jit(lambda s, b: train_step(cfg, s, b), in_shardings=(state_sharding, shd.batch_sharding(mesh)),
                   out_shardings=(state_sharding, shd.replicated(mesh)), donate_argnums=0)


@functools.lru_cache(maxsize=32)
def abstract_state(cfg: Config) -> TrainState:
    """jax.eval_shape of init_state(cfg), traced once per config and process."""
    return jax.eval_shape(lambda: init_state(cfg))


@functools.lru_cache(maxsize=8)
def _programs(cfg: Config, mesh):
    """(abstract state, state sharding, jitted init, jitted train step) of cfg on mesh.

    Cached per process so that repeated or resumed train() calls with one config reuse the
    traced and compiled programs instead of tracing, lowering and compiling them again.
    """
    abstract = abstract_state(cfg)
    state_sharding = shd.state_shardings(abstract, mesh, cfg.train.param_sharding)
    init = jax.jit(lambda: init_state(cfg), out_shardings=state_sharding)
    return abstract, state_sharding, init, compile_train_step(cfg, mesh, state_sharding)


def initial_state(cfg: Config, devices=None) -> TrainState:
    """The state a fresh train(cfg, ..., devices=devices) starts from, on that run's shardings."""
    return _programs(cfg, shd.make_mesh(devices))[2]()


def _check_workdir_config(cfg: Config, workdir: Path) -> None:
    """Refuse a work dir that belongs to a run with another config (train.steps may differ; a field
    the saved config predates counts as config_from_dict fills it in)."""
    path = workdir / "config.json"
    if path.exists():
        diffs = diff_fields(with_defaults(json.loads(path.read_text())), config_to_dict(cfg))
        if diffs:
            raise ValueError(f"work dir {workdir} belongs to a run with another config; differing fields "
                             f"(saved != requested): {'; '.join(diffs)}. Use a new --workdir.")


def _logged_step(line: str) -> int | None:
    """The step of one metrics.jsonl line; None for a line cut short by a killed process."""
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None


def _trim_metrics(path: Path, last_step: int) -> None:
    """Drop log lines past the restored step (and any cut-short line), so a resumed log has no
    duplicate steps."""
    if path.exists():
        steps = [(line, _logged_step(line)) for line in path.read_text().splitlines()]
        kept = [line for line, step in steps if step is not None and step <= last_step]
        atomic_write_text(path, "".join(l + "\n" for l in kept))


def train(cfg: Config, workdir: str | Path, *, steps: int | None = None, progress: bool = True,
          devices=None, max_seconds: float | None = None) -> tuple[TrainState, list[dict]]:
    """Train cfg in workdir up to step `steps` (default cfg.train.steps), resuming if possible.

    max_seconds: a wall-clock budget for this call's steps (compilation included); once it is spent
    the loop checkpoints the step it reached and returns (a later call resumes from there).

    The learning-rate schedule always spans cfg.train.steps, so stopping early and resuming
    later reproduces one uninterrupted run. Returns the final state and the metrics logged by
    this call. Raises NonFiniteLossError if the loss became NaN/inf (the last good checkpoint
    stays in workdir/checkpoints).
    """
    t = cfg.train
    stop = t.steps if steps is None else steps
    if stop < 1:
        raise ValueError(f"steps={stop}: expected >= 1")
    if max_seconds is not None and not max_seconds > 0:
        raise ValueError(f"max_seconds={max_seconds}: expected a positive number of seconds or None")
    workdir = Path(workdir).absolute()
    _check_workdir_config(cfg, workdir)
    mesh = shd.make_mesh(devices)
    if t.num_tasks % mesh.devices.size:
        raise ValueError(f"config field train.num_tasks={t.num_tasks}: expected a multiple of the "
                         f"{mesh.devices.size} devices")
    source = make_source(cfg)
    programs = _programs(cfg, mesh)
    workdir.mkdir(parents=True, exist_ok=True)
    ckpts = RunCheckpoints(workdir, keep=t.keep_checkpoints)
    try:
        return _train_loop(cfg, workdir, stop, progress, mesh, source, programs, ckpts, max_seconds)
    finally:
        ckpts.close()


def _train_loop(cfg, workdir, stop, progress, mesh, source, programs, ckpts, max_seconds):
    t = cfg.train
    abstract, state_sharding, init_fn, step_fn = programs
    latest = ckpts.latest_step()
    if latest is not None:
        check_architecture(ckpts.read_meta(latest)["config"], cfg)
    atomic_write_text(workdir / "config.json", json.dumps(config_to_dict(cfg), indent=2))
    if latest is None:
        state = init_fn()
    else:
        state, meta = ckpts.restore(latest, abstract_like(abstract, state_sharding))
        source.load_state_dict(meta["data_state"])
        if source.normalizer is not None and meta.get("normalizer") is not None:
            source.normalizer = normalizer_from_json(meta["normalizer"])
    start = int(state.step)
    metrics_path = workdir / "metrics.jsonl"
    _trim_metrics(metrics_path, start)

    def meta() -> dict:
        return {"format_version": FORMAT_VERSION, "config": config_to_dict(cfg), "data_state": source.state_dict(),
                "normalizer": normalizer_to_json(source.normalizer), "data_meta": source.data_meta,
                "jax_version": jax.__version__}

    history: list[dict] = []
    bar = progress_bar(stop, "train", initial=start, enabled=progress)
    last_time, last_step = time.perf_counter(), start
    deadline = None if max_seconds is None else last_time + max_seconds
    with open(metrics_path, "a") as log:
        for step in range(start + 1, stop + 1):
            state, metrics = step_fn(state, shd.put_batch(source.next(), mesh))
            if step == start + 1:  # the first step includes compilation: keep it out of steps/s
                jax.block_until_ready(metrics)
                last_time, last_step = time.perf_counter(), step
            out_of_time = deadline is not None and time.perf_counter() > deadline
            at_log = step % t.log_every == 0 or step == stop or out_of_time
            at_ckpt = step % t.checkpoint_every == 0 or step == stop or out_of_time
            if not (at_log or at_ckpt):
                continue
            bad = int(state.nonfinite_step)
            if bad >= 0:
                bar.close()
                good = ckpts.latest_step()
                raise NonFiniteLossError(f"loss became non-finite at step {bad + 1}; training stopped. Last good "
                                         f"checkpoint: step {good} in {ckpts.directory}" if good is not None else
                                         f"loss became non-finite at step {bad + 1}; no checkpoint was written yet")
            now = time.perf_counter()
            record = {"step": step, **{k: float(v) for k, v in metrics.items()},
                      "steps_per_sec": (step - last_step) / max(now - last_time, 1e-9)}
            last_time, last_step = now, step
            log.write(json.dumps(record) + "\n")
            log.flush()
            history.append(record)
            # the postfix first, without its own redraw: update() redraws at the bar's interval (progress.py)
            bar.set_postfix(loss=f"{record['loss']:.4f}", steps_s=f"{record['steps_per_sec']:.1f}", refresh=False)
            bar.update(step - bar.n)
            if at_ckpt:
                ckpts.save(step, state, meta())
            if out_of_time:
                break
    bar.close()
    return state, history

