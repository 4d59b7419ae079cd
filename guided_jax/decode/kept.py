"""Values derived from immutable objects (a model, a decoder, a ``Constraints`` value), kept
while those objects live, so that a call with the same object skips the work: the packed decoder
weights (``cpu_kernel.packed_weights``), a model's flattened arrays and a checked ``Constraints``
value (``stream.stream_step`` and ``generate``)."""

from __future__ import annotations

import functools
import threading
import weakref

import jax


class KeptWhileAlive:
    """Values kept for the last ``size`` objects while they live: by ``(id, *extra)``, each checked
    against a weak reference to its object (an id may be reused once the object is gone); an entry
    goes with its object. Keep only values of concrete (not traced) objects."""

    def __init__(self, size: int):
        self.size, self.entries = size, {}
        self.lock = threading.RLock()  # reentrant: a weak reference's callback may run while it is held

    def get(self, obj, *extra):
        """The value kept for ``obj`` and ``extra``, or None."""
        kept = self.entries.get((id(obj), *extra))
        return kept[1] if kept is not None and kept[0]() is obj else None

    def put(self, obj, value, *extra) -> None:
        key = (id(obj), *extra)
        with self.lock:
            while len(self.entries) >= self.size:
                self.entries.pop(next(iter(self.entries)))
            self.entries[key] = (weakref.ref(obj, functools.partial(self._forget, key)), value)

    def flattened(self, obj, prepare, *extra) -> tuple:
        """(treedef, leaves) of ``prepare(obj)`` (a pytree), kept for ``obj`` and ``extra`` where the
        leaves are concrete (a traced object is new in each trace): what a jitted call takes in
        place of a model whose ~100 Equinox modules would be flattened again on every call."""
        kept = self.get(obj, *extra)
        if kept is not None:
            return kept
        leaves, treedef = jax.tree.flatten(prepare(obj))
        leaves = tuple(leaves)
        if not any(isinstance(a, jax.core.Tracer) for a in leaves):
            self.put(obj, (treedef, leaves), *extra)
        return treedef, leaves

    def __contains__(self, key) -> bool:
        return key in self.entries

    def _forget(self, key, reference) -> None:
        with self.lock:
            if key in self.entries and self.entries[key][0] is reference:
                del self.entries[key]
