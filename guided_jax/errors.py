"""Exceptions raised by guided_jax. Each message names the argument and what is allowed."""


class GuidedJaxError(Exception):
    """Base class of every error guided_jax raises on purpose."""


class UnknownRobotError(GuidedJaxError, ValueError):
    """A robot name that is neither a shipped model nor an existing MJCF path."""


class InvalidModelError(GuidedJaxError, ValueError):
    """An MJCF file that does not compile, or lacks what guided_jax needs (joints, site)."""


class DatasetFormatError(GuidedJaxError, ValueError):
    """A dataset file that is corrupt, truncated or of an unknown format version."""
