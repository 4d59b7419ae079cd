"""Robot arms: shipped MJCF models, user MJCF loading, pure-JAX forward kinematics."""

from guided_jax.robots.kinematics import SiteKinematics
from guided_jax.robots.robot import DEFAULT_EE_SITE, PADDED_DIM, ROBOT_NAMES, Robot, load_robot

__all__ = ["DEFAULT_EE_SITE", "PADDED_DIM", "ROBOT_NAMES", "Robot", "SiteKinematics", "load_robot"]
