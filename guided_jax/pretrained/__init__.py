"""Pretrained models shipped with the package: ``load_pretrained(name)``, offline.

Each ``<name>.gjm`` (a ``save_model`` file) has a model card ``<name>.md`` beside it (data,
config, steps, validation and test figures measured on these very weights) and its training
log ``<name>.log.jsonl``. ``experiments/pretrained.py`` retrains any of them from scratch.
"""

from __future__ import annotations

from pathlib import Path

from guided_jax.errors import GuidedJaxError

PRETRAINED_DIR = Path(__file__).resolve().parent


class UnknownPretrainedError(GuidedJaxError, KeyError):
    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def available() -> tuple[str, ...]:
    """Names of the shipped models, e.g. ``("iiwa-joint", "multi-ee", "panda-ee", ...)``."""
    return tuple(sorted(p.stem for p in PRETRAINED_DIR.glob("*.gjm")))


def pretrained_path(name: str) -> Path:
    path = PRETRAINED_DIR / f"{name}.gjm"
    if not path.exists():
        raise UnknownPretrainedError(f"no pretrained model {name!r}; shipped: {', '.join(available()) or 'none'}")
    return path


def load_pretrained(name: str):
    """The shipped model ``name`` (a ``TrajectoryModel``); see ``available()``."""
    from guided_jax.model.io import load_model

    return load_model(pretrained_path(name))
