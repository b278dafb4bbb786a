"""Per-chunk inference latency (docs in tpflow_jax/benchmarks/latency.py): python bench/latency.py [--grid quick]."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tpflow_jax.benchmarks.latency import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
