"""Command line of one experiment script: ``python experiments/NAME.py [--quick] [--out DIR]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from guided_jax.experiments import run_experiment


def main(name: str, argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"experiments/{name}.py", description=f"paper experiment {name!r}")
    parser.add_argument("--out", default="experiments/out", help="results land in OUT/NAME/")
    parser.add_argument("--quick", action="store_true", help="fewer problems: minutes on a 2-core CPU")
    parser.add_argument("--problems", type=int, default=None, help="number of test problems (overrides --quick)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    results = run_experiment(name, Path(args.out) / name, quick=args.quick, seed=args.seed, problems=args.problems)
    print(json.dumps(results, indent=1, default=float))
    return 0
