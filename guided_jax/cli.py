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


def _devices(text: str) -> int | str:
    return text if text == "all" else _positive_int(text)


def _add_device_flags(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--devices", type=_devices, default=None,
                        help=f"{what} over this many devices, or 'all' (default: one device)")  # fmt: skip
    parser.add_argument("--distributed", action="store_true",
                        help="join a multi-host run (jax.distributed.initialize; coordinator from "
                             "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID or the cluster)")  # fmt: skip


def _start_distributed(args: argparse.Namespace) -> None:
    if args.distributed:
        from guided_jax.distributed import initialize

        initialize()


def _datagen(args: argparse.Namespace) -> int:
    _start_distributed(args)
    from guided_jax.data import generate_dataset
    from guided_jax.robots import load_robot

    robot = load_robot(args.robot, ee_site=args.ee_site)
    data = generate_dataset(
        robot, args.episodes, seed=args.seed, backend=args.backend, out=args.out,
        threads=args.threads, chunk_size=args.chunk_size, progress=not args.quiet, devices=args.devices,
    )  # fmt: skip
    meta = data.metadata
    print(
        f"wrote {args.out}: {len(data)} episodes of {robot.name} ({robot.dof} DoF), T = {data.horizon}, "
        f"backend {meta['backend']}, {meta['dropped']} unstable episodes dropped"
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    _start_distributed(args)
    from guided_jax.data import Dataset
    from guided_jax.model import named_config
    from guided_jax.train import TrainConfig, train

    data = Dataset.load(args.data)
    dim = 3 if args.space == "ee" else data.joints.shape[-1]
    options = ("batch_size", "learning_rate", "eval_every", "rec_threshold", "kl_threshold", "input_noise",
               "nll_beta", "rollout_passes", "rollout_mix", "lr_schedule", "checkpoint_metric")  # fmt: skip
    overrides = {k: getattr(args, k) for k in options if getattr(args, k) is not None}
    config = TrainConfig(steps=args.steps, seed=args.seed, **overrides)
    model = train(
        data, space=args.space, model_config=named_config(args.config, dim), train_config=config, out=args.out,
        split=(args.train_size, args.val_size, args.test_size), progress=not args.quiet, devices=args.devices,
    )  # fmt: skip
    print(f"best model: {args.out}/best.gjm ({model.config.decoder_layers} decoder layers, space {model.space})")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from guided_jax.demo import run_demo

    run_demo(args.out, model=args.model, seed=args.seed, execute=args.execute)
    return 0


def _experiment(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from guided_jax.experiments import EXPERIMENTS, run_experiment

    for name in EXPERIMENTS if args.name == "all" else (args.name,):
        results = run_experiment(name, Path(args.out) / name, quick=args.quick, seed=args.seed, problems=args.problems)
        print(json.dumps(results, indent=1, default=float))
        print(f"wrote {Path(args.out) / name}/results.json and figures ({results['seconds']:.0f} s)")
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
    datagen.add_argument("--chunk-size", type=_positive_int, default=4096,
                         help="episodes per chunk (one MJX call; the unit of resumption)")  # fmt: skip
    datagen.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_device_flags(datagen, "MJX backend: split each chunk's episodes")
    datagen.set_defaults(run=_datagen)

    from guided_jax.model import CONFIGS, SPACES
    from guided_jax.train.loop import CHECKPOINT_METRICS

    trainer = commands.add_parser("train", help="train a CVAE on a dataset file (resumes an interrupted run)")
    trainer.add_argument("--data", required=True, help="dataset file from guided-jax datagen")
    trainer.add_argument("--space", choices=SPACES, default="ee", help="end-effector (ee) or joint space")
    trainer.add_argument("--config", choices=tuple(CONFIGS), default="paper", help="model size")
    trainer.add_argument("--out", required=True, help="run folder, e.g. runs/panda-ee")
    trainer.add_argument("--steps", type=_positive_int, default=20_000, help="total optimisation steps")
    trainer.add_argument("--batch-size", type=_positive_int, default=None, help="default 256 (ee) / 128 (joint)")
    trainer.add_argument("--lr", dest="learning_rate", type=float, default=None, help="RAdam step size (5e-4)")
    trainer.add_argument("--lr-schedule", choices=("constant", "cosine"), default=None,
                         help="constant (default) or cosine decay to 2%% at --steps")  # fmt: skip
    trainer.add_argument("--eval-every", type=_positive_int, default=None, help="steps between evaluations")
    trainer.add_argument("--rec-threshold", type=float, default=None, help="xi_rec, nats per predicted scalar")
    trainer.add_argument("--kl-threshold", type=float, default=None, help="xi_kl, nats per latent scalar")
    trainer.add_argument("--input-noise", type=float, default=None, help="std of decoder-input noise (normalised)")
    trainer.add_argument("--nll-beta", type=float, default=None,
                         help="beta-NLL weighting of the reconstruction gradient, in [0, 1] (0: the NLL)")  # fmt: skip
    trainer.add_argument("--rollout-passes", type=int, default=None,
                         help="scheduled sampling: passes feeding the decoder its own means (0: off)")  # fmt: skip
    trainer.add_argument("--rollout-mix", type=float, default=None,
                         help="per-step probability of a predicted input in those passes, in [0, 1]")  # fmt: skip
    trainer.add_argument("--checkpoint-metric", choices=CHECKPOINT_METRICS, default=None,
                         help="what picks best.gjm: val_nll (default) or recon_err_mean (val. error)")  # fmt: skip
    trainer.add_argument("--train-size", type=_positive_int, default=20_000)
    trainer.add_argument("--val-size", type=_positive_int, default=2_048)
    trainer.add_argument("--test-size", type=_positive_int, default=2_048)
    trainer.add_argument("--seed", type=int, default=0)
    trainer.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_device_flags(trainer, "data parallel: split each batch")
    trainer.set_defaults(run=_train)

    demo = commands.add_parser("demo", help="the pretrained Panda model under every constraint kind, plots, execution")
    demo.add_argument("--out", default="demo_out", help="folder for the PNG plots and results.json")
    demo.add_argument("--model", default=None, help="a .gjm model file (default: the shipped panda-ee)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and of the samples")
    demo.add_argument("--no-execute", dest="execute", action="store_false", help="skip the simulated execution")
    demo.set_defaults(run=_demo)

    from guided_jax.experiments import EXPERIMENTS

    experiment = commands.add_parser("experiment", help="run one experiment of paper §IV: PNG figures, results.json")
    experiment.add_argument("name", choices=EXPERIMENTS + ("all",))
    experiment.add_argument("--out", default="experiments/out", help="results land in OUT/NAME/")
    experiment.add_argument("--quick", action="store_true", help="fewer problems: minutes on a 2-core CPU")
    experiment.add_argument("--problems", type=_positive_int, default=None, help="test problems (overrides --quick)")
    experiment.add_argument("--seed", type=int, default=0)
    experiment.set_defaults(run=_experiment)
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
