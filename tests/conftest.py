"""Test setup: JAX's persistent compilation cache (shared with subprocess tests), CPU only, and the
trained runs that several test files share (session-scoped, so each is trained once per session).

Every compilation goes into the persistent cache (min compile time 0), so subprocess tests and
functions re-traced by later tests load programs compiled earlier instead of compiling again. The cache
lives in $TPFLOW_JAX_CACHE (default .jax_cache at the repo root; "off": none).
XLA_FLAGS gets tests/helpers/common.py's FAST_COMPILE_FLAGS (LLVM optimisation turned down: the
suite is compile-bound) and those of its OPTIONAL_FAST_COMPILE_FLAGS this jaxlib knows; set
TPFLOW_TEST_XLA_DEFAULT_OPT=1 to run everything with XLA's defaults.
"""
import contextlib
import io
import os
from pathlib import Path

_WHERE = os.environ.setdefault("TPFLOW_JAX_CACHE", str(Path(__file__).resolve().parent.parent / ".jax_cache"))
CACHE = None if _WHERE == "off" else Path(_WHERE)  # "off": every test compiles afresh (as the CLI reads it)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TPFLOW_NO_PROGRESS", "1")
if CACHE is not None:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
if os.environ.get("TPFLOW_TEST_XLA_DEFAULT_OPT") != "1":  # 1: keep XLA's default optimisation everywhere
    from tests.helpers.common import FAST_COMPILE_FLAGS, OPTIONAL_FAST_COMPILE_FLAGS, supported_xla_flags

    _flags = os.environ.get("XLA_FLAGS", "").split()
    _fast = FAST_COMPILE_FLAGS + supported_xla_flags(tuple(f for f in OPTIONAL_FAST_COMPILE_FLAGS if f not in _flags))
    os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in _fast if f not in _flags])

import jax  # noqa: E402
import pytest  # noqa: E402

if CACHE is not None:
    jax.config.update("jax_compilation_cache_dir", str(CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.fixture(scope="session")
def state_run8(tmp_path_factory):
    """One uninterrupted run of the shared state-only tiny config (tests/helpers/common.py):
    (workdir, final state, history). Shared read-only: copy the work dir before changing it."""
    from tests.helpers.common import state_cfg
    from tpflow_jax.train import train

    workdir = tmp_path_factory.mktemp("state_run8")
    state, history = train(state_cfg(), workdir, progress=False)
    return workdir, state, history


FULL_TINY_ARGS = ("train", "--config", "tiny", "--steps", "2", "--set", "train.log_every=1",
                  "--set", "train.checkpoint_every=1")


@pytest.fixture(scope="session")
def full_tiny_run(tmp_path_factory):
    """The full tiny config (RGB + ResNet + state + text) trained 2 steps by `tpflow-jax train`
    (checkpoint every step): (workdir, exit code, stdout). The one compile of the image path's
    training; tests of the image path's forward reuse its checkpoint. Shared read-only."""
    from tpflow_jax.cli import main

    workdir = tmp_path_factory.mktemp("full_tiny") / "full"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([*FULL_TINY_ARGS[:3], "--workdir", str(workdir), *FULL_TINY_ARGS[3:]])
    return workdir, code, out.getvalue()


# ---- background jobs (tests/helpers/background.py) ----
def _starts_jobs(item) -> bool:
    return hasattr(getattr(item, "module", None), "start_background_jobs")


def pytest_collection_modifyitems(session, config, items):
    """Tests that own a background job run last, so their jobs overlap with all the other tests."""
    from tests.helpers import background

    if background.enabled():
        owners = [item for item in items if _starts_jobs(item)]
        items[:] = [item for item in items if not _starts_jobs(item)] + owners


def pytest_collection_finish(session):
    from tests.helpers import background

    if background.enabled() and not session.config.option.collectonly:
        modules = {item.module: None for item in session.items if _starts_jobs(item)}
        for module in modules:
            module.start_background_jobs()


def pytest_sessionfinish(session, exitstatus):
    from tests.helpers import background

    background.stop_all()
