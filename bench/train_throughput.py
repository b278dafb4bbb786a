"""Training throughput (docs in tpflow_jax/benchmarks/train_throughput.py): python bench/train_throughput.py."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tpflow_jax.benchmarks.train_throughput import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
