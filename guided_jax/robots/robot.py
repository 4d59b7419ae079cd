"""The :class:`Robot` value and :func:`load_robot`, for shipped arms and user MJCF files."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import equinox as eqx
import mujoco
import numpy as np
from jaxtyping import Array, Float

from guided_jax.errors import InvalidModelError, UnknownRobotError
from guided_jax.robots.kinematics import SiteKinematics
from guided_jax.robots.pd import joint_bounds, suggest_pd_gains

ROBOT_NAMES = ("panda", "sawyer", "iiwa", "jaco", "gen3", "ur5e")
PADDED_DIM = 7  # joint vectors are zero-padded to this size (paper §IV-A)
DEFAULT_EE_SITE = "ee_site"


class Robot(eqx.Module):
    """One arm: its MuJoCo model, limits, PD gains and a pure-JAX end-effector ``fk``.

    ``joint_range`` has shape (dof, 2) in rad (or m for slide joints); ``velocity_limits``
    (dof,) in rad/s, or None where no figure is published. ``kp``/``kv`` are the PD gains of
    the position servos, shape (dof,). The MuJoCo model is static (compared by identity).
    """

    name: str = eqx.field(static=True)
    mj_model: mujoco.MjModel = eqx.field(static=True)
    ee_site: str = eqx.field(static=True)
    kinematics: SiteKinematics
    # Static metadata is kept as tuples (hashable); the properties below return arrays.
    joint_range_: tuple[tuple[float, float], ...] = eqx.field(static=True)
    velocity_limits_: tuple[float, ...] | None = eqx.field(static=True)
    gains_: tuple[tuple[float, ...], tuple[float, ...]] = eqx.field(static=True)
    padded_dim: int = eqx.field(static=True, default=PADDED_DIM)

    @property
    def dof(self) -> int:
        return int(self.mj_model.nq)

    @property
    def joint_range(self) -> np.ndarray:
        return np.array(self.joint_range_, dtype=np.float64)

    @property
    def velocity_limits(self) -> np.ndarray | None:
        return None if self.velocity_limits_ is None else np.array(self.velocity_limits_)

    @property
    def kp(self) -> np.ndarray:
        return np.array(self.gains_[0])

    @property
    def kv(self) -> np.ndarray:
        return np.array(self.gains_[1])

    def fk(self, q: Float[Array, " dof"]) -> Float[Array, " 3"]:
        """End-effector site position (m, world frame) for joint positions ``q`` (dof,).

        Also accepts a padded vector (padded_dim,): the padding is ignored.
        """
        return self.kinematics(q)

    def pad(self, q: Float[Array, "*batch dof"]) -> Float[Array, "*batch padded_dim"]:
        """Zero-pad joint vectors to ``padded_dim`` along the last axis."""
        import jax.numpy as jnp

        width = [(0, 0)] * (q.ndim - 1) + [(0, self.padded_dim - self.dof)]
        return jnp.pad(q, width)


def _shipped_path(name: str) -> Path:
    return Path(str(resources.files("guided_jax.robots") / "assets" / f"{name}.xml"))


def _compile(path: Path) -> mujoco.MjSpec:
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        spec.compile()
    except Exception as err:  # MuJoCo raises ValueError with its own parser message.
        raise InvalidModelError(f"MJCF file {str(path)!r} does not compile: {err}") from err
    return spec


def _add_pd_servos(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Add one PD position servo per joint (gains from :func:`suggest_pd_gains`)."""
    model = spec.compile()
    kp, kv = suggest_pd_gains(model)
    for joint in spec.joints:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint.name)
        dof = int(model.jnt_dofadr[jid])
        actuator = spec.add_actuator()
        actuator.name = f"{joint.name}_servo"
        actuator.target = joint.name
        actuator.trntype = mujoco.mjtTrn.mjTRN_JOINT
        actuator.set_to_position(kp=float(kp[dof]), kv=float(kv[dof]))
        if model.jnt_limited[jid]:
            actuator.ctrlrange = model.jnt_range[jid]
            actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return spec.compile()


def _check_arm(model: mujoco.MjModel, path: Path) -> None:
    if model.njnt == 0:
        raise InvalidModelError(f"MJCF file {str(path)!r} has no joints")
    allowed = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    for j in range(model.njnt):
        if int(model.jnt_type[j]) not in allowed:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            raise InvalidModelError(
                f"MJCF file {str(path)!r}: joint {name!r} is {mujoco.mjtJoint(model.jnt_type[j]).name};"
                " only hinge and slide joints are allowed"
            )
    if model.nq > PADDED_DIM:
        raise InvalidModelError(f"MJCF file {str(path)!r} has {model.nq} joints; at most {PADDED_DIM} are supported")
    if model.nu and model.nu != model.njnt:
        raise InvalidModelError(
            f"MJCF file {str(path)!r} has {model.nu} actuators for {model.njnt} joints; "
            "give one position actuator per joint, or none (PD servos are then added)"
        )
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT) or int(model.actuator_biastype[a]) != int(
            mujoco.mjtBias.mjBIAS_AFFINE
        ):
            raise InvalidModelError(f"MJCF file {str(path)!r}: actuator {a} is not a joint position servo")
        if model.actuator_trnid[a, 0] != a:
            raise InvalidModelError(f"MJCF file {str(path)!r}: actuator {a} must drive joint {a} (same order)")


def load_robot(name_or_path: str | os.PathLike, *, ee_site: str = DEFAULT_EE_SITE) -> Robot:
    """Load a shipped arm by name (``ROBOT_NAMES``) or any MJCF file by path.

    A user file needs hinge or slide joints (at most 7) and a site named ``ee_site`` at the
    end effector; without actuators it gets PD position servos, one per joint.
    """
    text = os.fspath(name_or_path)
    if text in ROBOT_NAMES:
        path, name = _shipped_path(text), text
    elif text.endswith(".xml") or os.path.sep in text or os.path.exists(text):
        path, name = Path(text), Path(text).stem
        if not path.is_file():
            raise UnknownRobotError(f"robot {text!r}: no such MJCF file; shipped robots are {', '.join(ROBOT_NAMES)}")
    else:
        raise UnknownRobotError(
            f"unknown robot {text!r}; shipped robots are {', '.join(ROBOT_NAMES)}, or pass an MJCF path"
        )
    spec = _compile(path)
    model = spec.compile()
    _check_arm(model, path)
    if model.nu == 0:
        model = _add_pd_servos(spec)
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, ee_site)
    if site_id < 0:
        sites = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)]
        raise InvalidModelError(f"MJCF file {str(path)!r} has no site {ee_site!r} (ee_site); its sites: {sites}")
    low, high = joint_bounds(model)
    numeric = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "velocity_limits")
    velocity_limits = None
    if numeric >= 0:
        start, size = model.numeric_adr[numeric], model.numeric_size[numeric]
        velocity_limits = np.array(model.numeric_data[start : start + size], dtype=np.float64)
    return Robot(
        name=name,
        mj_model=model,
        ee_site=ee_site,
        kinematics=SiteKinematics.from_model(model, site_id),
        joint_range_=tuple((float(a), float(b)) for a, b in zip(low, high)),
        velocity_limits_=None if velocity_limits is None else tuple(float(v) for v in velocity_limits),
        gains_=(
            tuple(float(k) for k in model.actuator_gainprm[:, 0]),
            tuple(float(-k) for k in model.actuator_biasprm[:, 2]),
        ),
    )
