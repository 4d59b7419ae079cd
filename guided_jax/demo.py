"""``guided-jax demo``: the Panda end-effector model under every constraint kind, executed in simulation.

:func:`run_demo` takes a start, a goal and a demonstration from a few freshly simulated Panda
episodes and generates one trajectory per scenario: a prior sample, the demonstration's
posterior, a position cuboid, velocity and acceleration bounds (paper Table I), a via point
off the path (Brownian bridge) and sphere obstacles on the path (beam search). Every guided
scenario adapts the demonstration: it takes the posterior's latent (and the same key), so only
the guidance differs from the unguided posterior path, against which the bounds, via point and
obstacles are placed. (A prior sample may leave the robot's reach: on 512 test problems, 11 % of
session 27's ``panda-ee`` prior samples passed more than 1 m from the Panda's shoulder, 0.333 m
above its base, and no posterior did.)
One trajectory (the obstacle-avoiding one) is then executed on the simulated Panda
(:func:`guided_jax.execute.track_ee_path`). Writes ``paths_3d.png``, ``axes.png``,
``tracking.png`` and ``results.json`` into ``out_dir`` and prints a summary table.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from guided_jax.data.episodes import EpisodeConfig
from guided_jax.decode import Constraints, generate
from guided_jax.model.trained import TrajectoryModel

PRETRAINED_NAME = "panda-ee"
SAMPLE_INTERVAL = EpisodeConfig().sample_interval  # s between setpoints (0.05), as in the demonstrations
VELOCITY_BOUND, ACCELERATION_BOUND = 0.05, 0.02  # m per step and per step² (paper Table I)
VIA_OFFSET = 0.10  # m off the unguided (posterior) path, half way along it
OBSTACLE_RADIUS = 0.05  # m
IK_TOLERANCE = 0.005  # m: an IK solution further than this from the path is reported as a miss
OBSTACLE_FRACTIONS = (1 / 3, 2 / 3)  # where spheres sit on the unguided path, as fractions of its length
BEAM_SIZE, BEAM_TEMPERATURE = 25, 2.0
SHAPES = dict(max_via=1, max_obstacles=len(OBSTACLE_FRACTIONS))  # one shape: every scenario shares a compilation


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    kinds: tuple[str, ...]  # constraint kinds checked: position, velocity, acceleration, via, obstacles
    constraints: Constraints
    beam_size: int = 1
    temperature: float = 1.0
    demo: np.ndarray | None = None


def load_demo_model(model: TrajectoryModel | str | os.PathLike | None) -> TrajectoryModel:
    """The model the demo runs: ``model`` itself, a ``.gjm`` path, or the shipped ``panda-ee``."""
    from guided_jax.model.io import load_model
    from guided_jax.pretrained import UnknownPretrainedError, available, load_pretrained

    if model is None:
        try:
            model = load_pretrained(PRETRAINED_NAME)
        except UnknownPretrainedError:
            raise UnknownPretrainedError(
                f"the pretrained model {PRETRAINED_NAME!r} is not shipped with this installation "
                f"(shipped: {', '.join(available()) or 'none'}); train one and pass it with --model, e.g. "
                f"`python experiments/pretrained.py train {PRETRAINED_NAME}` then "
                f"`guided-jax demo --model runs/{PRETRAINED_NAME}/best.gjm`"
            ) from None
    elif not isinstance(model, TrajectoryModel):
        model = load_model(model)
    if model.space != "ee" or model.config.data_dim != 3:
        raise ValueError(f"the demo needs a 3-D end-effector model, got space {model.space!r}")
    return model


def pick_demonstration(ee: np.ndarray, detour: float = 1.5) -> int:
    """The longest move (start to goal) among episodes (N, T, 3) whose path is at most ``detour`` times as long
    (no sweep towards a random via point); the longest move of all if none is."""
    distance = np.linalg.norm(ee[:, -1] - ee[:, 0], axis=-1)
    length = np.linalg.norm(np.diff(ee, axis=1), axis=-1).sum(1)
    direct = length <= detour * distance
    return int(np.argmax(np.where(direct, distance, -1.0))) if direct.any() else int(np.argmax(distance))


# --- constraints placed against the unguided path (T, 3) -------------------------------------------------------


def position_box(path: np.ndarray, margin: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """A cuboid containing start and goal that halves the path's overshoot beyond them on every axis."""
    ends = path[[0, -1]]
    lo, hi = ends.min(0) - margin, ends.max(0) + margin
    below, above = np.maximum(lo - path.min(0), 0.0), np.maximum(path.max(0) - hi, 0.0)
    return lo - 0.5 * below, hi + 0.5 * above


def via_point(path: np.ndarray, t: int, offset: float = VIA_OFFSET) -> np.ndarray:
    """The path's sample t moved ``offset`` m perpendicular to the path, towards +z where possible."""
    tangent = path[t + 1] - path[t - 1]
    tangent = tangent / max(np.linalg.norm(tangent), 1e-9)
    for axis in np.eye(3)[[2, 0, 1]]:
        normal = axis - axis @ tangent * tangent
        if np.linalg.norm(normal) > 0.3:
            break
    return path[t] + offset * normal / np.linalg.norm(normal)


def arc_index(path: np.ndarray, fractions) -> np.ndarray:
    """Indices of the samples where the path (T, 3) has covered ``fractions`` of its length."""
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return np.clip(np.searchsorted(length, np.asarray(fractions) * length[-1]), 1, len(path) - 2)


def obstacles_on(path: np.ndarray, radius: float = OBSTACLE_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """Spheres centred on the path's samples nearest ``OBSTACLE_FRACTIONS`` of its length, kept 2 cm clear of
    start and goal."""
    centers = path[arc_index(path, OBSTACLE_FRACTIONS)]
    clearance = np.linalg.norm(centers[:, None] - path[None, [0, -1]], axis=-1).min(1)
    return centers, np.minimum(radius, clearance - 0.02).clip(0.005)


def violations(traj: np.ndarray, cons: Constraints) -> dict[str, float]:
    """Worst violation of each constraint kind by one trajectory (T, 3), as ``res.satisfied`` measures it."""

    def excess(values, box):
        return float(np.maximum(np.maximum(np.asarray(box.lower) - values, values - np.asarray(box.upper)), 0).max())

    via, obs = cons.via, cons.obstacles
    active = np.asarray(via.active)
    via_error = np.abs(traj[np.asarray(via.time)[active]] - np.asarray(via.position)[active]).max(initial=0.0)
    distance = np.linalg.norm(traj[:, None] - np.asarray(obs.center)[None], axis=-1)
    depth = np.where(np.asarray(obs.active)[None], np.asarray(obs.radius)[None] - distance, 0.0).max(initial=0.0)
    return {
        "position": excess(traj, cons.position),
        "velocity": excess(np.diff(traj, axis=0), cons.velocity),
        "acceleration": excess(np.diff(traj, n=2, axis=0), cons.acceleration),
        "via": float(via_error),
        "obstacles": max(float(depth), 0.0),
    }


def scenarios(demo: np.ndarray, unguided: np.ndarray, beam_size: int = BEAM_SIZE) -> list[Scenario]:
    """The guided scenarios adapting one demonstration (T, 3), placed against ``unguided`` (T, 3), the
    demonstration's posterior path."""
    t_via = int(arc_index(unguided, 0.5))
    centers, radii = obstacles_on(unguided)
    make = lambda **kw: Constraints.create(3, **SHAPES, **kw)  # noqa: E731
    v, a = VELOCITY_BOUND, ACCELERATION_BOUND
    spheres = make(obstacle_centers=centers, obstacle_radii=radii)
    via = make(via_times=[t_via], via_positions=[via_point(unguided, t_via)])
    bounds = make(velocity=(-v, v), acceleration=(-a, a))
    return [
        Scenario("position cuboid", ("position",), make(position=position_box(unguided)), demo=demo),
        Scenario("velocity + acceleration", ("velocity", "acceleration"), bounds, demo=demo),
        Scenario("via point (bridge)", ("via",), via, demo=demo),
        Scenario(f"obstacles, beam {beam_size}", ("obstacles",), spheres, beam_size, BEAM_TEMPERATURE, demo=demo),
    ]


# --- generation ------------------------------------------------------------------------------------------------


def _run(model, start, goal, scenario: Scenario, key, repeats: int, horizon: int) -> tuple[dict, np.ndarray]:
    call = lambda: generate(  # noqa: E731
        model, start, goal, scenario.constraints, key=key, demo=scenario.demo,
        beam_size=scenario.beam_size, temperature=scenario.temperature, horizon=horizon,
    )  # fmt: skip
    begin = time.perf_counter()
    res = jax.block_until_ready(call())
    first = time.perf_counter() - begin
    begin = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(call())
    per_call = (time.perf_counter() - begin) / repeats if repeats else float("nan")
    traj = np.asarray(res.trajectory, dtype=np.float64)
    sat = res.satisfied
    flags = [bool(getattr(sat, k)) for k in scenario.kinds] + [bool(sat.feasible)]
    worst = {k: float(getattr(sat, f"worst_{'obstacle' if k == 'obstacles' else k}")) for k in scenario.kinds}
    row = {
        "scenario": scenario.name,
        "constraints": list(scenario.kinds),
        "satisfied": all(flags) if scenario.kinds else None,
        "worst_violation": worst,
        "goal_gap_m": float(np.linalg.norm(traj[-2] - traj[-1])),  # last generated sample to the goal
        "log_prob": float(res.log_prob),
        "ms_per_trajectory": None if np.isnan(per_call) else 1e3 * per_call,  # after the compiling call
        "first_call_s": first,  # includes jit compilation
        "beam_size": scenario.beam_size,
        "temperature": scenario.temperature,
    }
    return row, traj


def _jsonable(cons: Constraints) -> dict:
    via, obs = cons.via, cons.obstacles
    active, on = np.asarray(via.active), np.asarray(obs.active)
    finite = lambda a: np.asarray(a, np.float64).tolist()  # noqa: E731  (inf becomes None in results.json)
    return {
        "position": [finite(cons.position.lower), finite(cons.position.upper)],
        "velocity": [finite(cons.velocity.lower), finite(cons.velocity.upper)],
        "acceleration": [finite(cons.acceleration.lower), finite(cons.acceleration.upper)],
        "via_times": np.asarray(via.time)[active].tolist(),
        "via_positions": np.asarray(via.position)[active].tolist(),
        "obstacle_centers": np.asarray(obs.center)[on].tolist(),
        "obstacle_radii": np.asarray(obs.radius)[on].tolist(),
    }


def _finite(value):
    """``value`` with every NaN or infinity replaced by None (strict JSON)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def run_demo(
    out_dir: str | os.PathLike = "demo_out",
    *,
    model: TrajectoryModel | str | os.PathLike | None = None,
    seed: int = 0,
    execute: bool = True,
    repeats: int = 3,
    episodes: int = 16,
    data=None,
    beam_size: int = BEAM_SIZE,
    verbose: bool = True,
) -> dict:
    """Run every scenario, execute the obstacle-avoiding trajectory, write plots and ``results.json``.

    ``model``: a ``TrajectoryModel``, a ``.gjm`` path, or None for the shipped ``panda-ee``.
    ``repeats`` timed calls per scenario after the first (compiling) one; ``episodes`` Panda episodes
    simulated to pick the demonstration from, or ``data`` (a Panda ``Dataset``) instead; ``beam_size`` of
    the obstacle scenario (paper: 25). Returns the results.
    """
    from guided_jax.data import generate_dataset
    from guided_jax.demo_plots import plot_axes, plot_paths, plot_tracking
    from guided_jax.execute import execute_joint_targets, track_ee_path
    from guided_jax.robots import load_robot

    say = print if verbose else (lambda *a, **k: None)
    began = time.perf_counter()
    source = "object" if isinstance(model, TrajectoryModel) else str(model or f"pretrained {PRETRAINED_NAME}")
    model = load_demo_model(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot = load_robot("panda")
    data = generate_dataset(robot, episodes, seed=seed, backend="mujoco") if data is None else data
    if data.robot != robot.name:
        raise ValueError(f"data must be Panda demonstrations, got {data.robot!r}")
    episodes = len(data)
    index = pick_demonstration(np.asarray(data.ee))
    demo, demo_joints = np.asarray(data.ee[index], np.float64), np.asarray(data.joints[index, :, : robot.dof])
    start, goal = demo[0], demo[-1]
    say(f"demonstration: episode {index} of {episodes} simulated (seed {seed}), {np.linalg.norm(goal - start):.3f} m")

    key = jax.random.key(seed)
    free = Constraints.create(3, **SHAPES)
    unguided = [Scenario("prior sample", (), free), Scenario("demonstration posterior", (), free, demo=demo)]
    rows, paths = [], {}
    for scenario in unguided:
        row, paths[scenario.name] = _run(model, start, goal, scenario, key, repeats, data.horizon)
        rows.append(row)
    posterior_path = paths["demonstration posterior"]
    all_scenarios = [*unguided, *scenarios(demo, posterior_path, beam_size)]
    for scenario in all_scenarios[2:]:
        say(f"generating: {scenario.name}")
        row, paths[scenario.name] = _run(model, start, goal, scenario, key, repeats, data.horizon)
        row["unguided_violation"] = {k: violations(posterior_path, scenario.constraints)[k] for k in scenario.kinds}
        row["constraint_values"] = _jsonable(scenario.constraints)
        rows.append(row)

    results = {
        "model": {"source": source, "space": model.space, "robot": model.robot, "config": model.config.to_dict()},
        "seed": seed,
        "demonstration": {"index": index, "episodes": episodes, "start": start.tolist(), "goal": goal.tolist()},
        "scenarios": rows,
        "paths": {name: p.tolist() for name, p in paths.items()},
    }
    obstacle = all_scenarios[-1]
    tracking = None
    if execute:
        say(f"executing on the simulated Panda: {obstacle.name}")
        path = paths[obstacle.name]
        begin = time.perf_counter()
        tracking = track_ee_path(robot, path, demo_joints[0])
        joints, ee, stable = execute_joint_targets(robot, tracking.joint_targets, feedforward=False)  # same IK
        bare = tracking._replace(joints=joints, ee=ee, error=np.linalg.norm(ee - path, axis=1), stable=stable)
        obs = obstacle.constraints.obstacles
        distance = np.linalg.norm(tracking.ee[:, None] - np.asarray(obs.center)[None], axis=-1)
        clearance = distance - np.asarray(obs.radius)
        results["execution"] = {
            "scenario": obstacle.name,
            "max_error_m": tracking.max_error,
            "rms_error_m": tracking.rms_error,
            "max_ik_error_m": float(tracking.ik_error.max()),
            "ik_restarts": tracking.ik_restarts,
            "stable": tracking.stable,
            "min_obstacle_clearance_m": float(clearance[:, np.asarray(obs.active)].min()),
            "peak_joint_speed_rad_s": (np.abs(np.diff(tracking.joints, axis=0)).max(0) / SAMPLE_INTERVAL).tolist(),
            "joint_speed_limits_rad_s": None if robot.velocity_limits is None else robot.velocity_limits.tolist(),
            "bare_pd_max_error_m": bare.max_error,
            "bare_pd_rms_error_m": bare.rms_error,
            "seconds": time.perf_counter() - begin,
            "measured_ee": tracking.ee.tolist(),
            "bare_pd_measured_ee": bare.ee.tolist(),
        }
        plot_tracking(out / "tracking.png", path, tracking, bare, SAMPLE_INTERVAL)
    plot_paths(out / "paths_3d.png", demo, paths, all_scenarios, None if tracking is None else tracking.ee)
    plot_axes(out / "axes.png", paths, all_scenarios)
    results["seconds"] = time.perf_counter() - began
    (out / "results.json").write_text(json.dumps(_finite(results), indent=1, allow_nan=False))
    say(summary_table(results))
    say(f"wrote {', '.join(sorted(p.name for p in out.glob('*') if p.suffix in ('.png', '.json')))} to {out}/ "
        f"in {results['seconds']:.1f} s")  # fmt: skip
    return results


# --- summary ---------------------------------------------------------------------------------------------------


def _violation_text(worst: dict[str, float]) -> str:
    if not worst:
        return "-"
    short = {"position": "pos", "velocity": "vel", "acceleration": "acc", "via": "via", "obstacles": "depth"}
    return " ".join(f"{short[k]} {1e3 * v:.2f}" for k, v in worst.items())


def summary_table(results: dict) -> str:
    """The printed table: one row per scenario (violations in mm, mm/step, mm/step²), then the execution."""
    header = ("scenario", "satisfied", "worst violation", "unguided", "goal gap mm", "log-prob", "ms/traj")
    lines = []
    for row in results["scenarios"]:
        sat = "-" if row["satisfied"] is None else ("yes" if row["satisfied"] else "NO")
        lines.append((
            row["scenario"], sat, _violation_text(row["worst_violation"]),
            _violation_text(row.get("unguided_violation", {})), f"{1e3 * row['goal_gap_m']:.1f}",
            f"{row['log_prob']:.1f}", "-" if row["ms_per_trajectory"] is None else f"{row['ms_per_trajectory']:.1f}",
        ))  # fmt: skip
    widths = [max(len(str(r[i])) for r in [header, *lines]) for i in range(len(header))]
    fmt = lambda r: "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    text = [fmt(header), "  ".join("-" * w for w in widths), *map(fmt, lines)]
    text.append("violations: mm (position, via, obstacle depth), mm/step (vel), mm/step² (acc); "
                "unguided: the demonstration posterior against the same constraints")  # fmt: skip
    ex = results.get("execution")
    if ex:
        mm = lambda key, digits: "n/a" if ex[key] is None or not np.isfinite(ex[key]) else f"{1e3 * ex[key]:.{digits}f}"  # noqa: E731
        text.append(
            f"executed '{ex['scenario']}' on the simulated Panda (mink IK, PD servos with inverse-dynamics "
            f"feedforward): tracking error max {mm('max_error_m', 3)} mm, RMS {mm('rms_error_m', 3)} mm "
            f"(IK {mm('max_ik_error_m', 3)} mm, {ex['ik_restarts']} IK restarts); obstacle clearance "
            f"{mm('min_obstacle_clearance_m', 1)} mm; bare PD targets lag: max {mm('bare_pd_max_error_m', 0)} mm, "
            f"RMS {mm('bare_pd_rms_error_m', 0)} mm"
        )
        if ex["max_ik_error_m"] is not None and ex["max_ik_error_m"] > IK_TOLERANCE:
            text.append(f"the IK missed the path by up to {mm('max_ik_error_m', 0)} mm (tolerance "
                        f"{1e3 * IK_TOLERANCE:.0f} mm): the path leaves the Panda's reach or the solver lost it, "
                        f"so the robot did not execute the planned path")  # fmt: skip
        if not ex["stable"]:
            text.append("the simulation went unstable (a jump between IK branches); later samples are missing")
        elif ex["joint_speed_limits_rad_s"]:
            ratio = np.max(np.divide(ex["peak_joint_speed_rad_s"], ex["joint_speed_limits_rad_s"]))
            text.append(f"peak joint speed: {ratio:.2f} x the published limit of the Panda's joints")
    return "\n".join(text)
