"""`tpflow-jax export`: an Orbax training checkpoint -> a LeRobot-style policy folder (docs/EXPORT.md).

    export_policy("runs/sim", "policies/sim", support="data/sim", task="tray_red_cube_a", shots=4)

The folder is built in a temporary sibling directory and renamed into place, so OUT is either
absent, the previous export, or complete.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from configs.serialize import config_to_dict
from tpflow_jax import export_format as fmt
from tpflow_jax import safetensors_io
from tpflow_jax.io import atomic_write_text, fsync_path
from tpflow_jax.policy_io import ACTION_KEY, DEFAULT_CAMERA, STATE_KEY, TASK_KEY, image_key


def _shape(x) -> tuple:
    return tuple(x.shape)


def stored_param_shapes(workdir: Path, step: int, use_ema: bool) -> dict[str, tuple]:
    """{flat name: shape} of the parameters stored in one checkpoint step, read from orbax metadata."""
    import orbax.checkpoint as ocp

    from tpflow_jax.checkpoint import checkpoint_dir, without_orbax_notices

    with without_orbax_notices():
        tree = ocp.StandardCheckpointer().metadata(checkpoint_dir(workdir) / str(step) / "state").item_metadata.tree
    params = tree["ema_params"] if use_ema and tree.get("ema_params") else tree["params"]
    return fmt.flatten_params(params, leaf=_shape)


def expected_param_shapes(cfg) -> dict[str, tuple]:
    """{flat name: shape} of the parameters cfg.model defines (traced, nothing computed)."""
    import jax

    from tpflow_jax.model import api

    shapes = jax.eval_shape(lambda k: api.init_params(cfg, k), jax.ShapeDtypeStruct((2,), np.uint32))
    return fmt.flatten_params(shapes, leaf=_shape)


def robot_section(cfg, action_mode: str | None) -> dict | None:
    """The action/state interface: from the demo dataset's metadata (data.source='sim'), else from
    `action_mode` (the simulator's fields), else None (a policy no robot runner can drive)."""
    from envs.interface import ACTION_DIM, ACTION_FIELDS, STATE_FIELDS

    m = cfg.model
    if cfg.data.source == "sim" and action_mode is None:
        from envs.dataset import read_meta

        try:
            meta = read_meta(cfg.data.root)["meta"]
        except (OSError, ValueError) as err:
            raise ValueError(f"export: cannot read the training dataset's metadata at data.root={cfg.data.root!r} "
                             f"({err}); pass --action-mode joint|ee to declare the action interface") from None
        return {"type": "so101", "action_mode": meta["action_mode"], "control_hz": meta["control_hz"],
                "state_fields": list(meta["state_fields"]), "action_fields": list(meta["action_fields"])}
    if action_mode is None:
        return None
    if action_mode not in ACTION_DIM:
        raise ValueError(f"export: action_mode={action_mode!r}; expected one of {sorted(ACTION_DIM)}")
    for field, have, want in (("model.action_dim", m.action_dim, ACTION_DIM[action_mode]),
                              ("model.obs.state_dim", m.obs.state_dim, len(STATE_FIELDS))):
        if have != want:
            raise ValueError(f"export: action_mode={action_mode!r} needs config field {field}={want}; the checkpoint "
                             f"has {have}")
    return {"type": "so101", "action_mode": action_mode, "control_hz": 10.0, "state_fields": list(STATE_FIELDS),
            "action_fields": list(ACTION_FIELDS[action_mode])}


def demos_from_dataset(root: str | Path, task: str | None, shots: int | None, cfg, camera: str) -> list[dict]:
    """K demonstrations of one task of a tpflow-sim-demos dataset in the policy's demo format
    (shots=None: as many as the task has, up to model.max_shots)."""
    from envs.dataset import load_demos, read_meta

    names = sorted(read_meta(root)["tasks"])
    if task is None:
        if len(names) != 1:
            raise ValueError(f"export: the support dataset {root} holds {len(names)} tasks; pick one with --task "
                             f"(e.g. {names[:4]})")
        task = names[0]
    k = cfg.model.max_shots if shots is None else shots
    if not 1 <= k <= cfg.model.max_shots:
        raise ValueError(f"export: --shots {k}; expected 1..model.max_shots={cfg.model.max_shots}")
    demos = load_demos(root, tasks=[task], max_episodes_per_task=k, with_images=cfg.model.obs.use_image)[task]
    if shots is not None and len(demos["lengths"]) < k:
        raise ValueError(f"export: task {task!r} of {root} has {len(demos['lengths'])} successful demos; --shots {k}")
    out = []
    for i, n in enumerate(demos["lengths"]):
        d = {STATE_KEY: demos["state"][i, :n], ACTION_KEY: demos["actions"][i, :n], TASK_KEY: demos["instruction"]}
        if "image" in demos:
            d[image_key(camera)] = demos["image"][i, :n]
        out.append(d)
    return out


def build_config(policy, robot: dict | None, source: dict, support: dict | None, program: bool) -> dict:
    cfg, m = policy.cfg, policy.cfg.model
    inputs = {STATE_KEY: {"type": "STATE", "shape": [m.obs.state_dim]}}
    if m.obs.use_image:
        inputs[image_key(policy.camera)] = {"type": "VISUAL", "shape": [3, m.obs.image_size, m.obs.image_size]}
    return {
        "type": "tpflow",
        "format": fmt.FORMAT,
        "format_version": fmt.FORMAT_VERSION,
        "variant": cfg.name,
        "architecture": {"context": m.context, "modulation": m.modulation, "prior": m.prior,
                         "reverse_attention": m.reverse_attention, "text_mode": m.obs.text_mode,
                         "use_image": m.obs.use_image},
        "chunk_size": m.horizon,
        "n_action_steps": policy.n_action_steps,
        "action_dim": m.action_dim,
        "action_mode": robot["action_mode"] if robot else None,
        "units": {"observation.state": robot["state_fields"] if robot else None,
                  "action": robot["action_fields"] if robot else None},
        "robot": robot,
        "camera": policy.camera,
        "input_features": inputs,
        "output_features": {ACTION_KEY: {"type": "ACTION", "shape": [m.action_dim]}},
        "ode": {"steps": cfg.flow.ode_steps, "solver": cfg.flow.solver},
        "normalization": {"file": fmt.NORMALIZATION_FILE, "mode": "mean_std"} if policy.normalizer else None,
        "weights": {"file": fmt.WEIGHTS_FILE, "naming": "flax parameter path joined by '.'",
                    "layout": "flax (Dense kernel (in, out); Conv kernel (kh, kw, in, out))",
                    "sha256": policy.weights_fingerprint()},
        "support": support,
        "program": {"file": fmt.PROGRAM_FILE, "inputs": "tpflow_jax/torch_policy/program.py"} if program else None,
        "source": source,
        "tpflow_config": config_to_dict(cfg),
    }


def export_policy(checkpoint: str | Path, out: str | Path, *, support: str | Path | None = None,
                  task: str | None = None, shots: int | None = None, action_mode: str | None = None,
                  camera: str = DEFAULT_CAMERA, n_action_steps: int | None = None, use_ema: bool = True,
                  overwrite: bool = False, program: bool = False) -> dict:
    """Write the policy folder OUT; returns its config.json content.

    program: also write online.pt2, the torch.export program of the online path (needs torch and,
    for variants that condition on demonstrations, `support`), checked against the eager policy."""
    import jax

    from tpflow_jax.checkpoint import checkpoint_dir, config_of, load_meta
    from tpflow_jax.policy import TPFlowPolicy

    out = Path(out).absolute()
    if out.exists() and not overwrite:
        raise ValueError(f"export: --out {out} exists; pass --overwrite to replace it")
    meta, workdir, step = load_meta(checkpoint)
    cfg = config_of(meta)
    if program and cfg.model.uses_support and support is None:
        raise ValueError(f"export --pt2: config {cfg.name!r} conditions on demonstrations; the program bakes in a "
                         "support set, so pass --support")
    fmt.check_supported(config_to_dict(cfg))
    fmt.check_weight_names(expected_param_shapes(cfg), stored_param_shapes(workdir, step, use_ema),
                           f"export: checkpoint {workdir} step {step} (config {cfg.name!r})")
    policy = TPFlowPolicy.from_checkpoint(checkpoint_dir(workdir) / str(step), use_ema=use_ema, camera=camera,
                                          n_action_steps=n_action_steps)
    robot = robot_section(cfg, action_mode)
    support_info = None
    if support is not None:
        if not cfg.model.uses_support:
            raise ValueError(f"export: --support given, but config {cfg.name!r} (model.context='none') uses none")
        demos = demos_from_dataset(support, task, shots, cfg, camera)
        policy.set_support(demos)
        support_info = {"file": fmt.SUPPORT_FILE, "task": policy.support_task, "shots": len(demos),
                        "dataset": str(Path(support).absolute())}
    source = {"checkpoint": str(workdir), "step": step, "use_ema": use_ema, "jax_version": jax.__version__}
    config = build_config(policy, robot, source, support_info, program)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        safetensors_io.save_file(tmp / fmt.WEIGHTS_FILE, {k: v.astype(np.float32) for k, v in policy.flat_params.items()},
                                 {"format": fmt.FORMAT, "naming": "flax"})
        if policy.normalizer:
            safetensors_io.save_file(tmp / fmt.NORMALIZATION_FILE, fmt.normalizer_to_tensors(policy.normalizer))
        if support_info:
            policy.save_prototypes(tmp / fmt.SUPPORT_FILE)
        atomic_write_text(tmp / fmt.CONFIG_FILE, json.dumps(config, indent=2) + "\n")
        if program:
            write_checked_program(tmp)
        _replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return config


def write_checked_program(policy_dir: Path, tol: float = 1e-5) -> None:
    """online.pt2 of the folder's torch policy; ValueError if torch is missing or the program disagrees."""
    try:
        import torch
    except ImportError:
        raise ValueError("export --pt2: needs torch (pip install -e '.[torch]')") from None
    from tpflow_jax.torch_policy import TPFlowTorchPolicy
    from tpflow_jax.torch_policy.program import export_program, load_program, program_inputs

    policy = TPFlowTorchPolicy.from_pretrained(policy_dir)
    export_program(policy, policy_dir / fmt.PROGRAM_FILE)
    batch = policy.fake_batch(3, seed=1)
    m = policy.cfg.model
    noise = torch.randn((3, m.horizon, m.action_dim), generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        diff = float((load_program(policy_dir / fmt.PROGRAM_FILE)(program_inputs(policy, batch), noise)
                      - policy.predict_action_chunk(batch, noise)).abs().max())
    if not diff <= tol:
        raise ValueError(f"export --pt2: the loaded program differs from the eager policy by {diff:.3g} > {tol}")


def _replace_dir(tmp: Path, out: Path) -> None:
    """Rename tmp to out; an existing out is moved aside first and removed only after the rename."""
    umask = os.umask(0)
    os.umask(umask)
    for f in tmp.iterdir():  # mkdtemp/mkstemp create 0700/0600; give the folder the usual permissions
        os.chmod(f, 0o666 & ~umask)
    os.chmod(tmp, 0o777 & ~umask)
    fsync_path(tmp)
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(tmp, out)
    fsync_path(out.parent)
    if old is not None:
        shutil.rmtree(old)
