"""guided_jax: learned, constrained, real-time robot motion generation (guided decoding).

Stages, one sub-package each: ``robots`` (MJCF arms, forward kinematics) → ``data``
(demonstrations simulated with MJX or MuJoCo C) → model → training → decoding.
"""

__version__ = "0.1.0"

from guided_jax import pretrained  # noqa: E402
from guided_jax.data import Dataset, EpisodeConfig, generate_dataset  # noqa: E402
from guided_jax.decode import (  # noqa: E402
    AccelerationBounds,
    Constraints,
    GenerateResult,
    Generator,
    PositionBounds,
    Satisfaction,
    SphereObstacles,
    StreamStepper,
    VelocityBounds,
    ViaPoint,
    generate,
    stream_init,
    stream_step,
)
from guided_jax.errors import DatasetFormatError, GuidedJaxError, InvalidModelError, UnknownRobotError  # noqa: E402
from guided_jax.model import TrajectoryModel, load_model, save_model  # noqa: E402
from guided_jax.pretrained import load_pretrained  # noqa: E402
from guided_jax.robots import ROBOT_NAMES, Robot, load_robot  # noqa: E402

__all__ = [
    "ROBOT_NAMES",
    "AccelerationBounds",
    "Constraints",
    "GenerateResult",
    "PositionBounds",
    "Satisfaction",
    "SphereObstacles",
    "VelocityBounds",
    "ViaPoint",
    "TrajectoryModel",
    "generate",
    "Generator",
    "load_pretrained",
    "pretrained",
    "load_model",
    "save_model",
    "StreamStepper",
    "stream_init",
    "stream_step",
    "Dataset",
    "DatasetFormatError",
    "EpisodeConfig",
    "GuidedJaxError",
    "InvalidModelError",
    "Robot",
    "UnknownRobotError",
    "__version__",
    "generate_dataset",
    "load_robot",
]
