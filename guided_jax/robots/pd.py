"""PD position-servo gains from a model's joint-space inertia.

Each joint gets the gains of a critically damped second-order system
``I_i q'' = kp (q* - q) - kv q'`` with natural frequency ``omega`` (rad/s), where ``I_i`` is the
diagonal of the mass matrix (armature included) averaged over random configurations inside
the joint range. The shipped MJCF files carry gains computed by this rule (rounded); user
MJCF files without actuators get them at load time.
"""

from __future__ import annotations

import mujoco
import numpy as np

DEFAULT_OMEGA = 4.0  # rad/s: a step settles (2 %) in about 1.5 s, inside a 3.2 s episode.
DEFAULT_ZETA = 1.0


def mean_joint_inertia(model: mujoco.MjModel, *, samples: int = 64, seed: int = 0) -> np.ndarray:
    """Mean diagonal of the mass matrix, shape (nv,), in kg m² (hinge) or kg (slide)."""
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    low, high = joint_bounds(model)
    full = np.zeros((model.nv, model.nv))
    total = np.zeros(model.nv)
    for _ in range(samples):
        data.qpos[:] = rng.uniform(low, high)
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, full)
        total += np.diag(full)
    return total / samples


def joint_bounds(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper joint positions, shape (nq,) each; unlimited joints get ±π."""
    limited = model.jnt_limited.astype(bool)
    low = np.where(limited, model.jnt_range[:, 0], -np.pi)
    high = np.where(limited, model.jnt_range[:, 1], np.pi)
    return low, high


def suggest_pd_gains(
    model: mujoco.MjModel, *, omega: float = DEFAULT_OMEGA, zeta: float = DEFAULT_ZETA
) -> tuple[np.ndarray, np.ndarray]:
    """Proportional and derivative gains ``(kp, kv)``, each shape (nv,)."""
    if omega <= 0 or zeta <= 0:
        raise ValueError(f"omega and zeta must be positive, got omega={omega}, zeta={zeta}")
    inertia = mean_joint_inertia(model)
    return omega**2 * inertia, 2.0 * zeta * omega * inertia


def actuator_block(model: mujoco.MjModel, kp: np.ndarray, kv: np.ndarray) -> str:
    """An MJCF ``<actuator>`` block of position servos for every hinge/slide joint."""
    lines = ["  <actuator>"]
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        dof = model.jnt_dofadr[j]
        lines.append(
            f'    <position name="{name}_servo" joint="{name}" kp="{kp[dof]:.4g}" kv="{kv[dof]:.4g}"'
            f' ctrlrange="{model.jnt_range[j, 0]:.4f} {model.jnt_range[j, 1]:.4f}"/>'
        )
    lines.append("  </actuator>")
    return "\n".join(lines)


if __name__ == "__main__":  # python -m guided_jax.robots.pd model.xml  -> prints <actuator>
    import sys

    mj_model = mujoco.MjModel.from_xml_path(sys.argv[1])
    print(actuator_block(mj_model, *suggest_pd_gains(mj_model)))
