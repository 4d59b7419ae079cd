"""``save_model`` / ``load_model``: a JSON header and ``eqx.tree_serialise_leaves`` weights.

File layout: the magic line ``GUIDED_JAX_MODEL 1\\n``, an 8-byte little-endian header length,
the UTF-8 JSON header (config, space, robot, dataset metadata, package version, training
summary, ``sha256`` of the weights), then the weights as written by
``eqx.tree_serialise_leaves`` (normalisation included).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
from pathlib import Path
from typing import Any

import equinox as eqx

from guided_jax.data.dataset import write_atomically
from guided_jax.errors import GuidedJaxError
from guided_jax.model.config import ModelConfig
from guided_jax.model.trained import TrajectoryModel, skeleton

MAGIC = b"GUIDED_JAX_MODEL 1\n"


class ModelFormatError(GuidedJaxError, ValueError):
    """A model file that is corrupt, truncated, of another format, or of mismatched shapes."""


def write_pytree(path: str | os.PathLike, header: dict[str, Any], tree) -> Path:
    """Write ``header`` (JSON) and the array leaves of ``tree`` atomically to ``path``."""
    path = Path(path)
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, tree)
    weights = buffer.getvalue()
    header = {**header, "sha256": hashlib.sha256(weights).hexdigest()}
    blob = json.dumps(header, sort_keys=True).encode()
    write_atomically(path, lambda f: f.write(MAGIC + struct.pack("<Q", len(blob)) + blob + weights))
    return path


def read_pytree(path: str | os.PathLike, like_from_header) -> tuple[dict[str, Any], Any]:
    """Read a file of :func:`write_pytree`; ``like_from_header(header)`` gives the structure."""
    path = Path(path)
    header, weights = _read(path)
    try:
        tree = eqx.tree_deserialise_leaves(io.BytesIO(weights), like_from_header(header))
    except ModelFormatError:
        raise  # like_from_header's own, already naming the file and the problem
    except (KeyError, ValueError, RuntimeError, TypeError) as err:
        raise ModelFormatError(f"file {str(path)!r} does not match its header: {err}") from err
    return header, tree


def save_model(path: str | os.PathLike, model: TrajectoryModel, *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` atomically; ``extra`` (JSON) lands in the header, e.g. dataset metadata."""
    from guided_jax import __version__

    header = {
        "kind": "model",
        "config": model.config.to_dict(),
        "space": model.space,
        "robot": model.robot,
        "package_version": __version__,
        "extra": extra or {},
    }
    return write_pytree(path, header, model)


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of a model file, without loading the weights."""
    return _read(Path(path))[0]


def model_like(header: dict[str, Any]) -> TrajectoryModel:
    """The structure of the model a header describes (no weights computed)."""
    return skeleton(ModelConfig.from_dict(header["config"]), header["space"], header["robot"])


def _read(path: Path) -> tuple[dict[str, Any], bytes]:
    if not path.is_file():
        raise FileNotFoundError(f"file {str(path)!r} does not exist")
    raw = path.read_bytes()
    if not raw.startswith(MAGIC):
        raise ModelFormatError(f"{str(path)!r} is not a guided_jax model file (bad magic line)")
    try:
        (length,) = struct.unpack("<Q", raw[len(MAGIC) : len(MAGIC) + 8])
        start = len(MAGIC) + 8
        header = json.loads(raw[start : start + length].decode())
    except (struct.error, ValueError, UnicodeDecodeError) as err:
        raise ModelFormatError(f"model file {str(path)!r} has a damaged header: {err}") from err
    weights = raw[start + length :]
    if hashlib.sha256(weights).hexdigest() != header.get("sha256"):
        raise ModelFormatError(f"model file {str(path)!r} fails its checksum: truncated or altered weights")
    return header, weights


def load_model(path: str | os.PathLike) -> TrajectoryModel:
    """Read a file written by :func:`save_model` (weights verified against their checksum)."""
    header = read_header(path)
    if header.get("kind") != "model":
        raise ModelFormatError(f"{str(path)!r} holds a {header.get('kind')!r}, not a model (save_model writes those)")
    try:
        model_like(header)
    except (KeyError, ValueError, TypeError) as err:
        raise ModelFormatError(f"model file {str(path)!r} has an invalid config: {err}") from err
    return read_pytree(path, model_like)[1]
