"""The demo's figures (matplotlib, Agg): 3-D paths with their constraints, per-axis curves, tracking."""

from __future__ import annotations

import itertools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

AXES = ("x", "y", "z")
COLORS = {"prior": "tab:blue", "guided": "tab:orange", "demo": "0.6", "measured": "k"}


def _box_edges(ax, lower, upper, **style) -> None:
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    corners = np.array(list(itertools.product(*zip(lo, hi))))
    for a, b in itertools.combinations(range(8), 2):
        if np.count_nonzero(corners[a] != corners[b]) == 1:
            ax.plot(*zip(corners[a], corners[b]), **style)


def _sphere(ax, center, radius, **style) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    x = center[0] + radius * np.cos(u) * np.sin(v)
    y = center[1] + radius * np.sin(u) * np.sin(v)
    z = center[2] + radius * np.cos(v)
    ax.plot_wireframe(x, y, z, **style)


def _draw_constraints(ax, cons) -> None:
    lower, upper = np.asarray(cons.position.lower), np.asarray(cons.position.upper)
    if np.isfinite(lower).all() and np.isfinite(upper).all():
        _box_edges(ax, lower, upper, color="tab:red", lw=0.8)
    via = cons.via
    for t, p in zip(np.asarray(via.time)[np.asarray(via.active)], np.asarray(via.position)[np.asarray(via.active)]):
        ax.scatter(*p, color="tab:purple", marker="X", s=60, label=f"via point (t={t})")
    obs = cons.obstacles
    for c, r in zip(np.asarray(obs.center)[np.asarray(obs.active)], np.asarray(obs.radius)[np.asarray(obs.active)]):
        _sphere(ax, c, r, color="tab:red", lw=0.4)


def plot_paths(path: Path, demo: np.ndarray, paths: dict, scenarios: list, measured: np.ndarray | None) -> None:
    """One 3-D panel per scenario: its path, the unguided one it adapts (the second scenario's: the
    demonstration posterior), the demonstration and the constraints."""
    cols = 3
    rows = -(-len(scenarios) // cols)
    fig = plt.figure(figsize=(5 * cols, 4.6 * rows))
    unguided = paths[scenarios[1].name]
    points = np.concatenate([demo, *paths.values()])
    center, half = 0.5 * (points.min(0) + points.max(0)), 0.55 * (points.max(0) - points.min(0)).max()
    for i, scenario in enumerate(scenarios):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        ax.set(xlim=(center[0] - half, center[0] + half), ylim=(center[1] - half, center[1] + half),
               zlim=(center[2] - half, center[2] + half))  # fmt: skip
        ax.set_box_aspect((1, 1, 1))  # equal scales: spheres look round
        ax.plot(*demo.T, color=COLORS["demo"], lw=1, label="demonstration")
        if i > 1:
            ax.plot(*unguided.T, color=COLORS["prior"], lw=1, ls="--", label=f"unguided ({scenarios[1].name})")
        traj = paths[scenario.name]
        ax.plot(*traj.T, color=COLORS["guided" if i > 1 else "prior"], lw=2, marker=".", ms=3, label=scenario.name)
        if measured is not None and i == len(scenarios) - 1:
            ax.plot(*measured.T, color=COLORS["measured"], lw=1, ls=":", label="executed (measured)")
        ax.scatter(*traj[0], color="tab:green", s=40, label="start")
        ax.scatter(*traj[-1], color="tab:red", marker="*", s=80, label="goal")
        _draw_constraints(ax, scenario.constraints)
        ax.set_title(scenario.name, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_axes(path: Path, paths: dict, scenarios: list) -> None:
    """Rows: position, velocity and acceleration per step; columns x, y, z; bounds dashed; the
    unguided path (the second scenario's) thin."""
    by_kind = {k: s for s in scenarios for k in s.kinds}
    unguided = paths[scenarios[1].name]
    fig, axes = plt.subplots(3, 3, figsize=(14, 9), sharex=True)
    t = np.arange(len(unguided))
    rows = (
        ("position (m)", lambda p: p, t, [by_kind.get("position"), by_kind.get("via")], "position"),
        ("velocity (m/step)", lambda p: np.diff(p, axis=0), t[1:], [by_kind.get("velocity")], "velocity"),
        ("acceleration (m/step²)", lambda p: np.diff(p, n=2, axis=0), t[1:-1], [by_kind.get("acceleration")],
         "acceleration"),
    )  # fmt: skip
    for r, (label, derive, times, shown, bound) in enumerate(rows):
        shown = [s for s in shown if s is not None]
        for d in range(3):
            ax = axes[r, d]
            ax.plot(times, derive(unguided)[:, d], color=COLORS["prior"], lw=1, label=scenarios[1].name)
            for s, color in zip(shown, ("tab:orange", "tab:purple")):
                ax.plot(times, derive(paths[s.name])[:, d], color=color, lw=1.5, label=s.name)
                box = getattr(s.constraints, bound)
                for limit in (box.lower[d], box.upper[d]):
                    if np.isfinite(limit):
                        ax.axhline(float(limit), color=color, ls="--", lw=0.8)
                via = s.constraints.via
                if r == 0 and "via" in s.kinds:
                    on = np.asarray(via.active)
                    ax.scatter(np.asarray(via.time)[on], np.asarray(via.position)[on][:, d], color=color, marker="X")
            ax.set_title(f"{label}, {AXES[d]}", fontsize=9)
            if r == 2:
                ax.set_xlabel("sample")
        axes[r, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tracking(path: Path, setpoints: np.ndarray, tracking, bare, dt: float) -> None:
    """Setpoints (``dt`` s apart) against the measured end effector per axis (feedforward, bare PD); errors."""
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    seconds = dt * np.arange(len(setpoints))
    for d in range(3):
        ax = axes[d]
        ax.plot(seconds, setpoints[:, d], color="tab:orange", lw=2, label="setpoints")
        ax.plot(seconds, tracking.ee[:, d], color="k", ls=":", label="measured (PD + feedforward)")
        ax.plot(seconds, bare.ee[:, d], color="tab:gray", ls="--", label="measured (bare PD targets)")
        ax.set_title(f"end effector {AXES[d]} (m)", fontsize=9)
        ax.set_xlabel("time (s)")
    axes[0].legend(fontsize=7)
    ax = axes[3]
    ax.semilogy(seconds, np.maximum(tracking.error, 1e-9) * 1e3, color="k", label="PD + feedforward")
    ax.semilogy(seconds, np.maximum(bare.error, 1e-9) * 1e3, color="tab:gray", ls="--", label="bare PD")
    ax.semilogy(seconds, np.maximum(tracking.ik_error, 1e-9) * 1e3, color="tab:green", lw=0.8, label="IK error")
    ax.set_title("tracking error (mm)", fontsize=9)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
