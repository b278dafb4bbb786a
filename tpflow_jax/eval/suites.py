"""Which tasks an evaluation runs, and the environment a checkpoint was trained for.

Evaluation suites (`--suite`): `target` (every held-out target task), `representative` (the seven
analogs of the paper's representative targets), `diagnostic` (the robustness diagnostics: base
tasks whose support demonstrations are degraded), `paper` (representative + diagnostic: the
paper's seven targets and its robustness table), `all` (target + diagnostic), `quickstart` (the
held-out tasks of the quickstart, see QUICKSTART_SOURCE), or task names separated by commas.
Source tasks are refused unless they are a diagnostic's base: few-shot evaluation is on tasks the
policy was not trained on.
"""
from __future__ import annotations

REPRESENTATIVE = ("pour_bottle_into_cup_left", "close_book_far", "grasp_spray_bottle", "marker_into_holder_a",
                  "cover_canister_00", "headphones_into_box_left", "press_stapler_08cm")
# The quickstart's few-shot problem: three families whose source tasks cover both values of the
# hidden parameter (which tray, which side, which press point); held out: the same families with
# a new colour, a wider layout or an unseen press point.
QUICKSTART_SOURCE = ("tray_red_cube_a", "tray_red_cube_b", "tray_blue_cube_a", "tray_green_cube_b",
                     "lift_red_cube_left", "lift_blue_cube_right", "lift_green_cube_left",
                     "press_stapler_06cm", "press_stapler_11cm")
QUICKSTART_TARGET = ("tray_purple_cube_b", "lift_orange_cube_right", "press_stapler_08cm")
SUITES = ("target", "representative", "diagnostic", "paper", "all", "quickstart")
DIAG_PREFIX = "diag_"


def eval_tasks(suite: str) -> tuple[str, ...]:
    """The task names of an evaluation suite (see the module docstring)."""
    from envs.tasks import TASK_NAMES, did_you_mean, get_spec, task_names

    if not isinstance(suite, str) or not suite.strip():
        raise ValueError(f"--suite={suite!r}: empty task list; expected one of {', '.join(SUITES)} or task names "
                         "separated by commas")
    named = {"target": task_names("target"), "representative": REPRESENTATIVE,
             "diagnostic": task_names("diagnostic"), "paper": REPRESENTATIVE + task_names("diagnostic"),
             "all": task_names("target") + task_names("diagnostic"),
             "quickstart": QUICKSTART_TARGET}
    if suite in named:
        names = named[suite]
    else:
        names = tuple(dict.fromkeys(n.strip() for n in suite.split(",") if n.strip()))
        if not names:
            raise ValueError(f"--suite={suite!r}: empty task list; expected one of {', '.join(SUITES)} or task "
                             "names separated by commas")
    unknown = [n for n in names if n not in TASK_NAMES]
    if unknown:
        hints = "".join(did_you_mean(n, TASK_NAMES + SUITES) for n in unknown)
        raise ValueError(f"--suite={suite!r}: unknown {', '.join(map(repr, unknown))}{hints}; expected an evaluation "
                         f"suite ({', '.join(SUITES)}) or task names separated by commas (`tpflow-jax tasks --suite "
                         "target`)")
    for n in names:
        if get_spec(n).split == "source":
            raise ValueError(f"--suite: task {n!r} is a source (training) task; few-shot evaluation runs held-out "
                             "target or diagnostic tasks (`tpflow-jax tasks --suite target`)")
    return names


def diagnostic_base(name: str) -> str | None:
    """The base task whose queries a diagnostic task runs (None for a non-diagnostic task)."""
    from envs.tasks import get_spec

    spec = get_spec(name)
    if spec.split != "diagnostic":
        return None
    prefix = f"{DIAG_PREFIX}{spec.perturbation}_"
    base = name[len(prefix):] if name.startswith(prefix) else ""
    return get_spec(base).name


def query_task(name: str) -> str:
    """The task whose episodes are the queries of eval task `name` (a diagnostic runs its base task)."""
    return diagnostic_base(name) or name


def env_config_for(cfg, data_meta: dict | None, action_mode: str | None = None):
    """The EnvConfig a checkpoint (its Config and stored data_meta) was trained for.

    Raises ValueError for a checkpoint not trained on the simulator, or when `action_mode` (if
    given) or the environment's observation disagree with what the checkpoint expects.
    """
    from envs.sim import ACTION_DIM, EnvConfig, STATE_OBS

    m = cfg.model
    if cfg.data.source != "sim":
        raise ValueError(f"checkpoint: config {cfg.name!r} was trained on data.source={cfg.data.source!r}, not on "
                         "the SO-101 simulator ('sim'); evaluate it with --suite toy")
    meta = data_meta or {}
    stored = meta.get("action_mode")
    by_dim = [mode for mode, d in ACTION_DIM.items() if d == m.action_dim]
    if stored is None and not by_dim:
        raise ValueError(f"checkpoint: model.action_dim={m.action_dim} matches no action mode of the simulator "
                         f"({ACTION_DIM})")
    trained = stored or by_dim[0]
    if action_mode is not None and action_mode != trained:
        raise ValueError(f"--action-mode={action_mode!r}: the checkpoint was trained with action mode {trained!r} "
                         f"(model.action_dim={m.action_dim}); evaluate it with --action-mode {trained}")
    if ACTION_DIM[trained] != m.action_dim:
        raise ValueError(f"checkpoint: action mode {trained!r} has {ACTION_DIM[trained]} dims but "
                         f"model.action_dim={m.action_dim}")
    image_size = m.obs.image_size if m.obs.use_image else 0
    fields = meta.get("state_fields")
    for state_obs in STATE_OBS:
        env_cfg = EnvConfig(action_mode=trained, image_size=image_size, state_obs=state_obs)
        if fields:
            matches = list(fields) == list(env_cfg.state_fields)
        else:  # a checkpoint without data_meta: the state size tells the observation apart
            matches = len(env_cfg.state_fields) == m.obs.state_dim
        if matches:
            return env_cfg
    raise ValueError(f"checkpoint: its state ({m.obs.state_dim} values, fields {meta.get('state_fields')}) is neither "
                     f"observation of the simulator ({', '.join(STATE_OBS)}); it was trained on other data")


def check_held_out(names, data_meta: dict | None) -> None:
    """Refuse query tasks the checkpoint was trained on (diagnostics run their base task by design)."""
    trained = set((data_meta or {}).get("tasks") or ())
    seen = [n for n in names if n in trained and diagnostic_base(n) is None]
    if seen:
        raise ValueError(f"--suite: task(s) {seen} were training tasks of this checkpoint; few-shot evaluation "
                         "needs held-out tasks")
