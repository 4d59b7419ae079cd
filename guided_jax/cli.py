"""The ``guided-jax`` command."""

from __future__ import annotations

import argparse
import sys

from guided_jax.errors import GuidedJaxError


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _datagen(args: argparse.Namespace) -> int:
    from guided_jax.data import generate_dataset
    from guided_jax.robots import load_robot

    robot = load_robot(args.robot, ee_site=args.ee_site)
    data = generate_dataset(
        robot, args.episodes, seed=args.seed, backend=args.backend, out=args.out,
        threads=args.threads, progress=not args.quiet,
    )  # fmt: skip
    meta = data.metadata
    print(
        f"wrote {args.out}: {len(data)} episodes of {robot.name} ({robot.dof} DoF), T = {data.horizon}, "
        f"backend {meta['backend']}, {meta['dropped']} unstable episodes dropped"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    from guided_jax import __version__
    from guided_jax.data import BACKENDS
    from guided_jax.robots import DEFAULT_EE_SITE, ROBOT_NAMES

    parser = argparse.ArgumentParser(prog="guided-jax", description=__doc__)
    parser.add_argument("--version", action="version", version=f"guided_jax {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    datagen = commands.add_parser("datagen", help="simulate PD demonstrations of one robot into a dataset file")
    datagen.add_argument("--robot", default="panda", help=f"one of {', '.join(ROBOT_NAMES)}, or an MJCF path")
    datagen.add_argument("--ee-site", default=DEFAULT_EE_SITE, help="end-effector site of a user MJCF")
    datagen.add_argument("--out", required=True, help="output file, e.g. data/panda.npz")
    datagen.add_argument("--episodes", type=_positive_int, default=24_576, help="episodes to keep (default 24576)")
    datagen.add_argument("--backend", choices=BACKENDS, default="auto", help="auto: MJX on a GPU, MuJoCo C on CPU")
    datagen.add_argument("--seed", type=int, default=0)
    datagen.add_argument("--threads", type=_positive_int, default=None, help="MuJoCo C threads (default: all cores)")
    datagen.add_argument("--quiet", action="store_true", help="no progress bar")
    datagen.set_defaults(run=_datagen)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (GuidedJaxError, ValueError, OSError) as err:
        print(f"guided-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"guided-jax {args.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
