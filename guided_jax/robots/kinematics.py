"""Pure-JAX forward kinematics of the chain from the world to one site of a MuJoCo model.

The chain is read once from a compiled ``mujoco.MjModel``; :func:`site_position` then runs in
plain ``jax.numpy`` (no MJX), so it jits, vmaps and differentiates inside decoding loops.
It follows MuJoCo's own kinematics (``mj_kinematics``): each body is placed by its fixed
offset from its parent, then moved by its joints in order, hinges about ``jnt_axis`` through
``jnt_pos`` and slides along ``jnt_axis``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float

from guided_jax.errors import InvalidModelError


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _axis_rotation(axis: Float[Array, " 3"], angle: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Rotation matrix of ``angle`` (rad) about the unit vector ``axis`` (Rodrigues)."""
    x, y, z = axis
    skew = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * skew + (1.0 - jnp.cos(angle)) * (skew @ skew)


class SiteKinematics(eqx.Module):
    """The world-to-site chain of one model as arrays; call it on ``q`` of shape (nq,)."""

    body_offset_pos: Float[Array, "nbody 3"]
    body_offset_rot: Float[Array, "nbody 3 3"]
    joint_axis: Float[Array, "njoint 3"]
    joint_anchor: Float[Array, "njoint 3"]
    site_offset: Float[Array, " 3"]
    joints_per_body: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    joint_qpos_index: tuple[int, ...] = eqx.field(static=True)
    joint_is_hinge: tuple[bool, ...] = eqx.field(static=True)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, site_id: int) -> SiteKinematics:
        body = int(model.site_bodyid[site_id])
        chain = []
        while body != 0:
            chain.append(body)
            body = int(model.body_parentid[body])
        chain.reverse()
        joints_per_body, joint_ids = [], []
        for b in chain:
            ids = list(range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]))
            joints_per_body.append(tuple(range(len(joint_ids), len(joint_ids) + len(ids))))
            joint_ids.extend(ids)
        for j in joint_ids:
            kind = int(model.jnt_type[j])
            if kind not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                raise InvalidModelError(
                    f"joint {name!r} is {mujoco.mjtJoint(kind).name}; only hinge and slide "
                    "joints are supported on the end-effector chain"
                )
        as_f32 = lambda a: jnp.asarray(np.asarray(a, dtype=np.float64), dtype=jnp.float32)  # noqa: E731
        return cls(
            body_offset_pos=as_f32(model.body_pos[chain]),
            body_offset_rot=as_f32(np.stack([_quat_to_mat(model.body_quat[b]) for b in chain])),
            joint_axis=as_f32(model.jnt_axis[joint_ids].reshape(-1, 3)),
            joint_anchor=as_f32(model.jnt_pos[joint_ids].reshape(-1, 3)),
            site_offset=as_f32(model.site_pos[site_id]),
            joints_per_body=tuple(joints_per_body),
            joint_qpos_index=tuple(int(model.jnt_qposadr[j]) for j in joint_ids),
            joint_is_hinge=tuple(int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE) for j in joint_ids),
        )

    def __call__(self, q: Float[Array, " nq"]) -> Float[Array, " 3"]:
        """Site position in the world frame (m) for joint positions ``q`` (rad or m)."""
        pos = jnp.zeros(3, dtype=q.dtype)
        rot = jnp.eye(3, dtype=q.dtype)
        for b, joints in enumerate(self.joints_per_body):
            pos = pos + rot @ self.body_offset_pos[b]
            rot = rot @ self.body_offset_rot[b]
            for j in joints:
                angle = q[self.joint_qpos_index[j]]
                if self.joint_is_hinge[j]:
                    anchor = pos + rot @ self.joint_anchor[j]
                    rot = rot @ _axis_rotation(self.joint_axis[j], angle)
                    pos = anchor - rot @ self.joint_anchor[j]
                else:
                    pos = pos + rot @ (self.joint_axis[j] * angle)
        return pos + rot @ self.site_offset
