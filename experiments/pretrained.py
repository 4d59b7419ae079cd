"""Retrain the shipped pretrained models from scratch, one command each.

    python experiments/pretrained.py train panda-ee          # data (if missing) + training
    python experiments/pretrained.py install panda-ee        # copy runs/<name>/best.gjm into the package
    python experiments/pretrained.py card panda-ee           # evaluate the shipped weights, write the card

``train`` simulates the demonstrations it needs into ``--data-dir`` (24,576 episodes per robot,
or the recipe's ``episodes`` for its training robots, seed 0: MJX on a GPU, MuJoCo C on CPU;
resumable), then trains into ``--runs/<name>`` (resumable: rerun the same command). ``card``
evaluates ``guided_jax/pretrained/<name>.gjm`` on its test split and writes ``<name>.md`` and
``<name>.json`` beside it, so every figure in a model card comes from the shipped weights.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from guided_jax.data import DEFAULT_SPLIT, Dataset, generate_dataset  # noqa: E402
from guided_jax.pretrained import PRETRAINED_DIR  # noqa: E402

EPISODES, SPLIT = 24_576, DEFAULT_SPLIT  # split: train, validation, test


@dataclasses.dataclass(frozen=True)
class Recipe:
    """Which robots a model learns from, is validated and tested on, and how it is trained (the
    fields named as in ``TrainConfig`` pass to it unchanged)."""

    train_robots: tuple[str, ...]
    space: str
    val_robot: str | None = None  # None: the validation split of the (single) training robot
    test_robot: str | None = None  # None: the test split of the (single) training robot
    config: str = "compact"
    steps: int = 30_000
    learning_rate: float = 1e-3
    lr_schedule: str = "constant"
    batch_size: int | None = None  # None: the paper's 256 (ee) / 128 (joint)
    # simulated per training robot (seed 0); beyond EPISODES the extra ones join the training split,
    # whose validation and test splits stay those of the 24,576 (a longer dataset extends a shorter one)
    episodes: int = EPISODES
    kl_threshold: float = 2.0
    rec_threshold: float = -6.0
    input_noise: float = 0.05
    nll_beta: float = 0.0
    rollout_passes: int = 0  # parallel scheduled sampling (TrainConfig.rollout_passes)
    rollout_mix: float = 1.0
    seed: int = 0  # the initial weights, batches and noise
    checkpoint_metric: str = "val_nll"  # what picks the shipped step (TrainConfig.checkpoint_metric)
    model_overrides: dict = dataclasses.field(default_factory=dict)  # ModelConfig fields over `config`
    note: str = ""


# Paper §IV-C: train on iiwa + UR5e + Sawyer end-effector data, validate on Jaco, test on Panda;
# the single-robot baselines of that experiment use the same validation and test robots.
_MULTI = dict(space="ee", val_robot="jaco", test_robot="panda")
# As shipped: panda-ee on a GPU (batch 256, cosine learning rate); the others on a 2-core CPU
# (benchmarks/RESULTS.md), batch 64 and the steps each run reached; the multi-robot model and its
# baselines at the same 3,000 steps. On a GPU, pass --set batch_size=null (the paper's 256 / 128).
_CPU = dict(batch_size=64)
RECIPES: dict[str, Recipe] = {
    # Trained on one H200 beside a second run (benchmarks/RESULTS.md, session 27) as two calls of
    # `benchmarks/gpu_recon.sh OUT MINUTES 64000 0.5 64 0 135168`, the second resuming the first; 135,168
    # episodes (131,072 for training: on the 20,000 the posterior overfitted, 0.51 cm on training
    # trajectories against 1.10 on test ones); the shipped weights are the best validation reconstruction.
    "panda-ee": Recipe(("panda",), "ee", steps=64_000, lr_schedule="cosine", episodes=135_168, nll_beta=0.5,
                       checkpoint_metric="recon_err_mean", model_overrides={"embed_dim": 64},
                       note="Panda end-effector positions (m); trained on one H200 (sharing it with a second run)"),
    "panda-joint": Recipe(("panda",), "joint", steps=2_750, **_CPU, note="Panda joint positions (rad)"),
    "iiwa-joint": Recipe(("iiwa",), "joint", steps=2_000, **_CPU, note="KUKA LBR iiwa joint positions (rad)"),
    "multi-ee": Recipe(("iiwa", "ur5e", "sawyer"), **_MULTI, steps=3_000, **_CPU,
                       note="end-effector positions of three arms (m)"),
    "iiwa-ee": Recipe(("iiwa",), **_MULTI, steps=3_000, **_CPU, note="single-robot baseline of multi-ee"),
    "ur5e-ee": Recipe(("ur5e",), **_MULTI, steps=3_000, **_CPU, note="single-robot baseline of multi-ee"),
    "sawyer-ee": Recipe(("sawyer",), **_MULTI, steps=3_000, **_CPU, note="single-robot baseline of multi-ee"),
}  # fmt: skip


BACKEND = "auto"  # set by --backend


def dataset(robot: str, data_dir: Path, *, episodes: int = EPISODES, progress: bool = True) -> Dataset:
    """The robot's first ``episodes`` demonstrations (seed 0), simulated once and cached in
    ``data_dir`` (``ROBOT.npz``; ``ROBOT-EPISODES.npz`` for another count)."""
    path = data_dir / (f"{robot}.npz" if episodes == EPISODES else f"{robot}-{episodes}.npz")
    if path.exists():
        return Dataset.load(path)
    data_dir.mkdir(parents=True, exist_ok=True)
    return generate_dataset(robot, episodes, seed=0, out=path, progress=progress, backend=BACKEND)


def _parse_overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, _, text = pair.partition("=")
        if not _:
            raise SystemExit(f"--set expects key=value, got {pair!r}")
        out[key] = json.loads(text)
    return out


def episodes_of(recipe: Recipe, robot: str) -> int:
    """Episodes simulated for ``robot``: the recipe's for its training robots, else the 24,576."""
    return recipe.episodes if robot in recipe.train_robots else EPISODES


def splits(recipe: Recipe, data_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(train, val, test) arrays in physical units for the recipe's space, and their description."""
    pick = (lambda d: d.ee) if recipe.space == "ee" else (lambda d: d.joints)
    if recipe.episodes < EPISODES:
        raise SystemExit(
            f"episodes: at least {EPISODES:,} per robot (for the validation and test splits), got {recipe.episodes}"
        )
    robots = sorted({*recipe.train_robots, recipe.val_robot or "", recipe.test_robot or ""} - {""})
    loaded = {r: dataset(r, data_dir, episodes=episodes_of(recipe, r)) for r in robots}  # each read once
    # every episode past validation and test trains, where the recipe simulates more than the 24,576
    parts = {r: d.split(None if len(d) > EPISODES else SPLIT[0], *SPLIT[1:]) for r, d in loaded.items()}
    train = np.concatenate([pick(parts[r][0]) for r in recipe.train_robots])
    val = pick(parts[recipe.val_robot or recipe.train_robots[0]][1])
    test = pick(parts[recipe.test_robot or recipe.train_robots[0]][2])
    checksums = {r: d.checksum() for r, d in loaded.items()}
    meta = {
        "train_robots": list(recipe.train_robots),
        "val_robot": recipe.val_robot or recipe.train_robots[0],
        "test_robot": recipe.test_robot or recipe.train_robots[0],
        "episodes_per_robot": recipe.episodes,
        "split": [len(parts[recipe.train_robots[0]][0]), *SPLIT[1:]],
        "dataset_sha256": checksums,
    }
    return train, val, test, meta


def recipe_as_set(name: str, args: argparse.Namespace) -> Recipe:
    """The recipe ``name`` with ``--set``'s fields: the model's join its ``model_overrides``, so the
    run's header records the recipe as run."""
    from guided_jax.model import ModelConfig

    recipe = RECIPES[name]
    overrides = _parse_overrides(args.set)
    model_keys = {f.name for f in dataclasses.fields(ModelConfig)}
    recipe_keys = {f.name for f in dataclasses.fields(Recipe)}
    unknown = set(overrides) - model_keys - recipe_keys
    if unknown:
        raise SystemExit(f"--set: unknown keys {sorted(unknown)}")
    model_overrides = {**recipe.model_overrides, **{k: v for k, v in overrides.items() if k in model_keys}}
    return dataclasses.replace(recipe, **{k: v for k, v in overrides.items() if k in recipe_keys},
                               model_overrides=model_overrides)  # fmt: skip


def train(name: str, args: argparse.Namespace) -> None:
    from guided_jax.model import named_config
    from guided_jax.train import TrainConfig
    from guided_jax.train import train as run_training

    recipe = recipe_as_set(name, args)
    model_config = dataclasses.replace(named_config(recipe.config, 3 if recipe.space == "ee" else 7),
                                       **recipe.model_overrides)  # fmt: skip
    run_name = name + (f"-{args.suffix}" if args.suffix else "")
    train_x, val_x, _, meta = splits(recipe, Path(args.data_dir))
    # every field a recipe shares with TrainConfig (learning rate, thresholds, seed, ...) passes as it is
    names = lambda cls: {f.name for f in dataclasses.fields(cls)}  # noqa: E731
    shared = (names(TrainConfig) & names(Recipe)) - {"steps"}
    cfg = TrainConfig(**{k: getattr(recipe, k) for k in shared}, steps=args.steps or recipe.steps,
                      eval_every=args.eval_every,
                      fused_attention={"auto": None, "on": True, "off": False}[args.fused_attention])  # fmt: skip
    started = time.perf_counter()
    run_training(
        (train_x, val_x), space=recipe.space, model_config=model_config,
        train_config=cfg, out=Path(args.runs) / run_name, robot="+".join(recipe.train_robots),
        progress=not args.quiet, metadata={"pretrained": name, "recipe": dataclasses.asdict(recipe), **meta},
        max_seconds=args.max_minutes * 60 if args.max_minutes else None,
    )  # fmt: skip
    print(f"{run_name}: trained for {time.perf_counter() - started:.0f} s into {Path(args.runs) / run_name}")


def data(name: str, args: argparse.Namespace) -> None:
    recipe = recipe_as_set(name, args)
    for robot in {*recipe.train_robots, recipe.val_robot, recipe.test_robot} - {None}:
        found = dataset(robot, Path(args.data_dir), episodes=episodes_of(recipe, robot), progress=not args.quiet)
        print(f"{robot}: {len(found)} episodes")


def install(name: str, args: argparse.Namespace) -> None:
    run = Path(args.runs) / name
    PRETRAINED_DIR.mkdir(exist_ok=True)
    shutil.copyfile(run / "best.gjm", PRETRAINED_DIR / f"{name}.gjm")
    shutil.copyfile(run / "log.jsonl", PRETRAINED_DIR / f"{name}.log.jsonl")
    print(f"installed {run / 'best.gjm'} as {PRETRAINED_DIR / (name + '.gjm')}")


def card(name: str, args: argparse.Namespace) -> None:
    """Evaluate the shipped weights on the recipe's test split; write <name>.md and <name>.json."""
    import jax

    from guided_jax.metrics import trajectory_distances
    from guided_jax.model.io import read_header
    from guided_jax.pretrained import load_pretrained, pretrained_path

    recipe = RECIPES[name]
    _, _, test_x, meta = splits(recipe, Path(args.data_dir))
    test_x = test_x[: args.test_size]
    model, header = load_pretrained(name), read_header(pretrained_path(name))
    extra = header["extra"]
    dof = 6 if meta["test_robot"] == "ur5e" else None
    dist = trajectory_distances(model, test_x, key=jax.random.key(0), dof=dof)
    unit = "m" if recipe.space == "ee" else "deg"
    figures = {
        "name": name,
        "space": recipe.space,
        "unit": unit,
        "test_robot": meta["test_robot"],
        "test_trajectories": int(len(test_x)),
        **{k: _summary(v) for k, v in dist.items() if not k.endswith("_traj")},
    }
    log = [json.loads(line) for line in (PRETRAINED_DIR / f"{name}.log.jsonl").read_text().splitlines() if line]
    best = next((r for r in log if r["step"] == extra["step"]), None)  # the shipped step's evaluation
    if best is None:
        raise SystemExit(f"{name}.log.jsonl has no evaluation at the shipped step {extra['step']}: "
                         f"install the model and its log from the same run")  # fmt: skip
    segments = _train_segments(log)
    card_json = {"figures": figures, "best_validation": best, "steps_trained": log[-1]["step"],
                 "train_seconds": sum(segments), "train_calls": len(segments), "config": header["config"],
                 "recipe": extra["recipe"],
                 "train_config": extra["train_config"], "data": {k: meta[k] for k in meta}}  # fmt: skip
    (PRETRAINED_DIR / f"{name}.json").write_text(json.dumps(card_json, indent=1) + "\n")
    (PRETRAINED_DIR / f"{name}.md").write_text(_card_markdown(name, recipe, card_json))
    print(json.dumps(figures, indent=1))
    print(f"wrote {PRETRAINED_DIR / (name + '.md')}")


def _train_segments(log: list[dict]) -> list[float]:
    """Wall seconds of each call of a training run, from its log (a resumed run restarts its clock)."""
    ends = [a["seconds"] for a, b in zip(log, log[1:], strict=False) if b["seconds"] < a["seconds"]]
    return [*ends, log[-1]["seconds"]]


def _summary(values) -> dict:
    values = np.asarray(values, np.float64)
    return {"mean": float(values.mean()), "median": float(np.median(values)), "p95": float(np.quantile(values, 0.95))}


def _schedule(tc: dict) -> str:
    if tc.get("lr_schedule", "constant") == "cosine":
        return f"cosine decay to {tc['lr_final_fraction']:g}× over {tc['steps']:,} steps"
    return "constant"


def _calls(card: dict) -> str:
    calls = card.get("train_calls", 1)
    return f" (over {calls} calls, each resuming the last)" if calls > 1 else ""


_METRIC_NAMES = {"val_nll": "validation NLL", "recon_err_mean": "validation reconstruction error"}


def _card_markdown(name: str, recipe: Recipe, card: dict) -> str:
    f, best, cfg, tc = card["figures"], card["best_validation"], card["config"], card["train_config"]
    u = f["unit"]
    rows = "\n".join(
        f"| {label} | {f[key + '_last']['mean']:.4g} | {f[key + '_last']['median']:.4g} | "
        f"{f[key + '_mean']['mean']:.4g} | {f[key + '_mean']['median']:.4g} |"
        for label, key in (("posterior reconstruction (mean latent, mean path)", "posterior"),
                           ("prior sample (sampled latent, sampled path)", "prior"))
    )  # fmt: skip
    data = card["data"]
    return f"""# Model card: `{name}`

{recipe.note}. Load with `guided_jax.load_pretrained("{name}")`; retrain from scratch with
`python experiments/pretrained.py train {name}` (then `install {name}` and `card {name}`).

## Data
- Training: {", ".join(data["train_robots"])} ({data["split"][0]:,} trajectories each), validation:
  {data["val_robot"]} ({data["split"][1]:,}), test: {data["test_robot"]} ({f["test_trajectories"]:,}); T = 64,
  {recipe.space} space. Demonstrations: `guided_jax.generate_dataset(robot, {data["episodes_per_robot"]}, seed=0)`
  (PD-controlled episodes; SHA-256 of the datasets in `{name}.json`).

## Model and training
- Config: `{recipe.config}` — width {cfg["embed_dim"]}, encoder depth {cfg["encoder_depth"]}, latents
  K = {cfg["num_latents"]} × m = {cfg["latent_dim"]}, decoder {cfg["decoder_layers"]} layers × {cfg["decoder_heads"]}
  heads, velocity tokens {cfg["velocity_tokens"]}, goal-offset tokens {cfg["goal_offset_tokens"]}.
- RAdam lr {tc["learning_rate"]} ({_schedule(tc)}), batch {tc["batch_size"]}, mixup {tc["mixup"]}, decoder-input
  noise {tc["input_noise"]}, ξ_rec {tc["rec_threshold"]}, ξ_kl {tc["kl_threshold"]};
  {card["steps_trained"]:,} of {tc["steps"]:,} planned steps in {card["train_seconds"] / 60:.1f} min{_calls(card)};
  shipped weights: the best {_METRIC_NAMES[tc.get("checkpoint_metric", "val_nll")]}, at step {best["step"]:,}.

## Validation (at the shipped step, from the training log)
val NLL {best["val_nll"]:.2f} nats per trajectory (rec {best["val_rec"]:.3f} nats per element, KL
{best["val_kl"]:.3f} nats per latent scalar); posterior reconstruction of {tc["eval_size"]} validation
trajectories: {best["recon_err_last"]:.4g} at x_(T-1), {best["recon_err_mean"]:.4g} over the trajectory
({"m" if recipe.space == "ee" else "rad RMSE"}).

## Test figures, measured on these weights (`python experiments/pretrained.py card {name}`)
Distance to the original test trajectory ({u}; {"L2" if u == "m" else "RMSE over joints"}):

| samples | at x_(T-1), mean | median | over the trajectory, mean | median |
|---|---:|---:|---:|---:|
{rows}
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("action", choices=("data", "train", "install", "card"))
    parser.add_argument("names", nargs="+", choices=tuple(RECIPES) + ("all",))
    parser.add_argument("--data-dir", default=str(REPO / "data"))
    parser.add_argument("--runs", default=str(REPO / "runs"))
    parser.add_argument("--steps", type=int, default=None, help="total steps (default: the recipe's)")
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (checkpointed) after this long")
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--test-size", type=int, default=SPLIT[2], help="test trajectories for the card")
    parser.add_argument("--backend", default="auto", help="datagen backend: auto, mjx or mujoco")
    parser.add_argument("--set", action="append", default=[], help="override a recipe/model field: key=json")
    parser.add_argument("--suffix", default="", help="run folder runs/<name>-<suffix> (for variants)")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--fused-attention", choices=("auto", "on", "off"), default="auto",
                        help="attention in the training step as one Pallas kernel (auto: on GPUs)")  # fmt: skip
    args = parser.parse_args(argv)
    global BACKEND
    BACKEND = args.backend
    names = list(RECIPES) if "all" in args.names else args.names
    for name in names:
        {"data": data, "train": train, "install": install, "card": card}[args.action](name, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
