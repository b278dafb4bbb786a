"""`tpflow-jax seeds` under its earlier name (the commands in results/REPRODUCTION.md):

    python bench/scripts/aggregate_seeds.py RUN... [--vs METHOD] [--json OUT]
"""
import sys

from tpflow_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["seeds", *sys.argv[1:]]))
