"""Test setup: JAX's persistent compilation cache (shared with subprocess tests), CPU only."""
import os
from pathlib import Path

CACHE = Path(os.environ.setdefault("TPFLOW_JAX_CACHE", str(Path(__file__).resolve().parent.parent / ".jax_cache")))
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TPFLOW_NO_PROGRESS", "1")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", str(CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
