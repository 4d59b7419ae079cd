"""The :class:`Dataset` of demonstrations, its file format and its splits.

File format (``.npz``, version 1): an uncompressed zip of three NumPy ``.npy`` members,

- ``joints.npy``: float32 (N, T, 7), joint positions in rad (m for slide joints), zero-padded;
- ``ee.npy``: float32 (N, T, 3), end-effector site positions in m, world frame;
- ``meta.json.npy``: uint8 bytes of a UTF-8 JSON object with ``format`` ("guided_jax.dataset"),
  ``version`` (1), ``robot``, ``metadata`` (seed, dt, gains, package version, ...) and
  ``sha256``, the hex digest of the raw bytes of ``joints`` then ``ee`` (C order).

Members carry a fixed timestamp, so the same data always give the same file, byte for byte.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from guided_jax.errors import DatasetFormatError

FORMAT_NAME = "guided_jax.dataset"
FORMAT_VERSION = 1
DEFAULT_SPLIT = (20_000, 2_048, 2_048)  # train, validation, test (paper §IV-B)
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """Demonstrations of one robot: ``joints`` (N, T, 7) rad and ``ee`` (N, T, 3) m, float32."""

    joints: np.ndarray
    ee: np.ndarray
    robot: str
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.joints.ndim != 3 or self.ee.ndim != 3 or self.ee.shape[-1] != 3:
            raise ValueError(f"joints must be (N, T, d) and ee (N, T, 3); got {self.joints.shape} and {self.ee.shape}")
        if self.joints.shape[:2] != self.ee.shape[:2]:
            raise ValueError(f"joints {self.joints.shape} and ee {self.ee.shape} disagree on (N, T)")

    def __len__(self) -> int:
        return int(self.joints.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.joints.shape[1])

    def subset(self, indices: np.ndarray | slice) -> "Dataset":
        return Dataset(self.joints[indices], self.ee[indices], self.robot, dict(self.metadata))

    def split(
        self, train: int | None = DEFAULT_SPLIT[0], val: int = DEFAULT_SPLIT[1], test: int = DEFAULT_SPLIT[2]
    ) -> tuple["Dataset", "Dataset", "Dataset"]:
        """Deterministic split into consecutive blocks: validation first, then test, then train.

        ``train=None`` takes every remaining episode. Episodes are independent draws, so blocks
        are as random as a shuffle, and a dataset extended with more episodes keeps its
        validation and test sets.
        """
        for name, size in (("val", val), ("test", test), ("train", train)):
            if size is not None and size < 1:
                raise ValueError(f"{name} must be a positive count, got {size}")
        rest = len(self) - val - test
        train = rest if train is None else train
        if train < 1 or train > rest:
            raise ValueError(
                f"cannot split {len(self)} episodes into train={train}, val={val}, test={test}: "
                f"need at least {val + test + max(train, 1)} episodes"
            )
        return (
            self.subset(slice(val + test, val + test + train)),
            self.subset(slice(0, val)),
            self.subset(slice(val, val + test)),
        )

    def checksum(self) -> str:
        digest = hashlib.sha256()
        for array in (self.joints, self.ee):
            digest.update(np.ascontiguousarray(array, dtype=np.float32).tobytes())
        return digest.hexdigest()

    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "robot": self.robot,
            "metadata": self.metadata,
            "sha256": self.checksum(),
        }
        members = {
            "joints.npy": np.ascontiguousarray(self.joints, dtype=np.float32),
            "ee.npy": np.ascontiguousarray(self.ee, dtype=np.float32),
            "meta.json.npy": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8),
        }
        write_atomically(path, lambda f: _write_zip(f, members))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Dataset":
        """Read and verify a file written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset file {str(path)!r} does not exist")
        try:
            with np.load(path, allow_pickle=False) as archive:
                names = set(archive.files)
                if names != {"joints", "ee", "meta.json"}:
                    raise DatasetFormatError(f"{str(path)!r} is not a guided_jax dataset (members {sorted(names)})")
                meta = json.loads(archive["meta.json"].tobytes().decode())
                joints, ee = archive["joints"], archive["ee"]
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, UnicodeDecodeError) as err:
            raise DatasetFormatError(f"dataset file {str(path)!r} is corrupt or truncated: {err}") from err
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            raise DatasetFormatError(
                f"{str(path)!r} has format {meta.get('format')!r} version {meta.get('version')!r}; "
                f"this guided_jax reads {FORMAT_NAME!r} version {FORMAT_VERSION}"
            )
        dataset = cls(joints, ee, meta["robot"], meta["metadata"])
        if dataset.checksum() != meta["sha256"]:
            raise DatasetFormatError(f"dataset file {str(path)!r} fails its checksum: the data were altered or damaged")
        return dataset


def _write_zip(file, members: dict[str, np.ndarray]) -> None:
    with zipfile.ZipFile(file, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, array in members.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, array, allow_pickle=False)
            info = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue())


def write_atomically(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
