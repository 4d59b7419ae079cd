"""Scaling out with JAX's own machinery: one mesh axis ``data`` over devices and hosts.

Data parallelism only. A batch (of episodes to simulate, of trajectories to train on) is split
along the mesh axis ``data``; parameters are replicated; XLA partitions the program from the
shardings and inserts the collectives itself (the gradient all-reduce). Nothing here is
home-made communication.

Several hosts: start every process with :func:`initialize` (``jax.distributed.initialize``),
then run the same program on each (single program, multiple data). Each process builds only
its own rows of every batch (:func:`shard_rows`, ``jax.make_array_from_process_local_data``)
and reads replicated results; files are written by process 0 (:func:`is_main`), so a run
folder must be on storage every host sees.

Results do not depend on the number of devices: the work of episode ``i`` depends only on
``(seed, i)`` and a training batch only on ``(seed, step)``, so a mesh changes where the work
runs, not what it computes (up to the summation order of cross-device reductions).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"
Devices = int | str | Mesh | None  # how callers choose devices: a count, "all", a mesh, or None (default device)


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    local_device_ids: Sequence[int] | None = None,
) -> None:
    """Join a multi-host run: ``jax.distributed.initialize``, once per process, before any JAX work.

    Arguments left out are read from ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0),
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``; what is still unset JAX detects from the
    cluster (SLURM, Open MPI, Kubernetes, Cloud TPU). Calling it again is a no-op.
    """
    if jax.distributed.is_initialized():
        return
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    num_processes = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes must be a positive integer, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process_id must be in [0, {num_processes}), got {process_id}")
    jax.distributed.initialize(coordinator, num_processes, process_id, local_device_ids=local_device_ids)


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {text!r}") from None


def _mesh(devices: Sequence[jax.Device]) -> Mesh:
    # Ordered by process, then id: each process's devices hold one contiguous block of rows.
    ordered = sorted(devices, key=lambda d: (d.process_index, d.id))
    return Mesh(np.array(ordered), (DATA_AXIS,))


def local_mesh(devices: int | None = None) -> Mesh:
    """A ``data`` mesh over this process's first ``devices`` devices (all of them by default)."""
    local = jax.local_devices()
    if devices is None:
        devices = len(local)
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or not 1 <= devices <= len(local):
        raise ValueError(f"devices must be an integer in [1, {len(local)}] (this process's devices), got {devices!r}")
    return _mesh(local[: int(devices)])


def global_mesh() -> Mesh:
    """A ``data`` mesh over every device of every process."""
    return _mesh(jax.devices())


def resolve_mesh(devices: Devices) -> Mesh | None:
    """``None`` (no mesh: JAX's default device), ``"all"`` (:func:`global_mesh`), a count of
    devices (in a multi-host run only the count of all of them), or a mesh with a ``data`` axis."""
    if devices is None:
        return None
    if isinstance(devices, Mesh):
        if devices.axis_names != (DATA_AXIS,):
            raise ValueError(f"mesh must have the single axis {DATA_AXIS!r}, got axes {devices.axis_names}")
        return devices
    if devices == "all":
        return global_mesh()
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
        raise ValueError(f"devices must be None, 'all', a positive integer or a Mesh, got {devices!r}")
    if jax.process_count() > 1:
        if devices != jax.device_count():
            raise ValueError(f"in a run of {jax.process_count()} processes devices must be 'all' or "
                             f"{jax.device_count()} (every device), got {devices}")  # fmt: skip
        return global_mesh()
    if devices > jax.device_count():
        raise ValueError(f"devices={devices} but only {jax.device_count()} are present: {jax.devices()}")
    return local_mesh(int(devices))


def mesh_size(mesh: Mesh) -> int:
    return int(mesh.shape[DATA_AXIS])


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split along ``data``, the rest whole."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A whole copy on every device of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec())


def replicate(tree, mesh: Mesh):
    """Every array of ``tree`` copied to every device of ``mesh`` (other leaves unchanged).

    The values must be the same on every process (they are: same seed, same files)."""
    sharding = replicated(mesh)

    def put(x):
        if not eqx.is_array(x):
            return x
        if jax.process_count() > 1 and isinstance(x, jax.Array) and x.is_fully_addressable:
            # a process-local array: from the host (JAX moves no array across hosts)
            if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=jax.random.key_impl(x))
            x = np.asarray(x)
        return jax.device_put(x, sharding)

    return jax.tree.map(put, tree)


def process_rows(mesh: Mesh, n: int) -> slice:
    """Rows of an ``(n, ...)`` batch split along ``data`` that this process's devices hold."""
    if n % mesh_size(mesh):
        raise ValueError(f"a batch of {n} rows cannot be split evenly over {mesh_size(mesh)} devices")
    spans = [index[0] for index in data_sharding(mesh).addressable_devices_indices_map((n,)).values()]
    lo, hi = min(s.start or 0 for s in spans), max(n if s.stop is None else s.stop for s in spans)
    if (hi - lo) * mesh_size(mesh) != n * len(spans):  # a mesh not built by local_mesh / global_mesh
        raise ValueError("this process's devices must be consecutive along the mesh's 'data' axis")
    return slice(lo, hi)


def shard_rows(local: np.ndarray, mesh: Mesh, n: int) -> jax.Array:
    """A global ``(n, ...)`` array split along ``data`` from this process's rows ``local``
    (``local = full[process_rows(mesh, n)]``); each process transfers only its own rows."""
    return jax.make_array_from_process_local_data(data_sharding(mesh), local, (n, *local.shape[1:]))


def gather(x: jax.Array) -> np.ndarray:
    """The whole of a (possibly multi-host) array as NumPy, on every process."""
    if x.is_fully_addressable or x.is_fully_replicated:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def broadcast_from_first(tree):
    """Process 0's values of a pytree of NumPy arrays, on every process (identity for one process)."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree))


def is_main() -> bool:
    """Whether this process writes files and shows progress (process 0)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process gets here (no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
