"""Caches bounded in bytes: :class:`BoundedCache` (least recently used dropped first) and the measure
it uses, :func:`nbytes`.

Every cache the dashboard keeps is one of these (or a :class:`calm_viz.scenarios.ScenarioCache`, which
keys one by a scenario's identity), with its byte budget named where it is built:

* the rollouts of the pair and the baselines (``app/evaluation.py``, ``ROLLOUT_CACHE_BYTES``);
* the pretrained and sweep pairs loaded (``app/session.py``, ``PAIR_CACHE_BYTES``);
* the offset + threshold fits (``baselines.py``, ``FIT_CACHE_BYTES``).

A value is measured once, when it is stored: the bytes of the tensors and arrays it reaches (each
storage counted once, a view as the whole storage it keeps alive) plus Python's size of the objects
around them. A value larger than the whole budget is returned but not kept.

What the caches drop is freed, but glibc's allocator keeps freed memory of its per-thread arenas for
reuse, fragmented, so a server's resident memory climbs without a plateau although what it holds
does not: :func:`trim_heap` hands it back (``malloc_trim``); the dashboard's job thread calls it when
it becomes idle.

Torch-free: tensors and arrays are recognised by what they offer (``untyped_storage``, ``nbytes``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import threading
from collections import OrderedDict
from dataclasses import fields, is_dataclass
from typing import Any, Callable, Hashable

MAX_DEPTH = 8
""":func:`nbytes` follows references at most this deep."""
ARRAY_HEADER = 112
"""Bytes of a numpy array object besides its data (``sys.getsizeof`` would count an owner's data too)."""


def nbytes(value: Any) -> int:
    """The memory ``value`` holds: tensors' and arrays' storages (each once), nn.Module parameters and
    buffers, and the Python objects that reach them (dataclasses, objects' attributes, dicts, lists,
    tuples, sets, strings)."""
    return _Measure().of(value, 0)


class _Measure:
    def __init__(self):
        self.seen: set[int] = set()

    def of(self, value, depth: int) -> int:
        if value is None or isinstance(value, (bool, int, float, complex)):
            return sys.getsizeof(value)
        if id(value) in self.seen or depth > MAX_DEPTH:
            return 0
        self.seen.add(id(value))
        if hasattr(value, "untyped_storage"):  # a torch tensor: its storage, shared by views, once
            storage = value.untyped_storage()
            key = ("storage", storage.data_ptr(), storage.device.type)
            if storage.data_ptr() and key in self.seen:
                return sys.getsizeof(value)
            self.seen.add(key)
            return sys.getsizeof(value) + storage.nbytes()
        if isinstance(getattr(value, "nbytes", None), int) and hasattr(value, "base"):  # a numpy array
            base = value
            while getattr(base, "base", None) is not None and hasattr(base.base, "nbytes"):
                base = base.base
            key = ("array", id(base))
            if key in self.seen:
                return ARRAY_HEADER
            self.seen.add(key)
            return ARRAY_HEADER + base.nbytes
        if isinstance(value, (str, bytes, bytearray)):
            return sys.getsizeof(value)
        if hasattr(value, "parameters") and hasattr(value, "buffers"):  # an nn.Module
            inner = list(value.parameters()) + list(value.buffers())
            return sys.getsizeof(value) + sum(self.of(t, depth + 1) for t in inner)
        if isinstance(value, dict):
            inner = [*value.keys(), *value.values()]
        elif isinstance(value, (list, tuple, set, frozenset)):
            inner = list(value)
        elif is_dataclass(value):
            inner = [getattr(value, f.name, None) for f in fields(value)]
        elif hasattr(value, "__dict__") and not callable(value):
            inner = list(vars(value).values())
        else:
            return sys.getsizeof(value)
        return sys.getsizeof(value) + sum(self.of(v, depth + 1) for v in inner)


class BoundedCache:
    """Values by key, least recently used dropped first beyond ``max_bytes`` (:func:`nbytes` of the
    values kept) or, if given, ``max_items`` entries. Thread-safe; ``compute`` runs outside the lock."""

    def __init__(self, max_bytes: int, *, max_items: int | None = None, measure: Callable[[Any], int] = nbytes):
        if max_bytes < 0 or (max_items is not None and max_items < 0):
            raise ValueError("a cache's bounds must be >= 0")
        self.max_bytes, self.max_items, self.measure = max_bytes, max_items, measure
        self._items: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.bytes = 0
        """What the values kept hold now (:func:`nbytes` when each was stored)."""
        self.hits = self.misses = self.evictions = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key) -> bool:
        return key in self._items

    def get(self, key: Hashable, compute: Callable[[], Any]):
        """The value kept for ``key``, or ``compute()`` (then kept if it fits the budget)."""
        with self._lock:
            if key in self._items:
                self.hits += 1
                self._items.move_to_end(key)
                return self._items[key][0]
            self.misses += 1
        value = compute()
        self.put(key, value)
        return value

    def put(self, key: Hashable, value) -> None:
        size = self.measure(value)
        with self._lock:
            if key in self._items:
                self.bytes -= self._items.pop(key)[1]
            if size > self.max_bytes:
                return
            self._items[key] = (value, size)
            self.bytes += size
            while self.bytes > self.max_bytes or (self.max_items is not None and len(self._items) > self.max_items):
                _, (_, dropped) = self._items.popitem(last=False)
                self.bytes -= dropped
                self.evictions += 1

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.bytes = 0


_MALLOC_TRIM: list = []
"""glibc's ``malloc_trim``, or False where there is none, once looked up."""


def trim_heap() -> bool:
    """Return freed heap memory to the operating system (glibc's ``malloc_trim(0)``; tens of
    milliseconds on a dashboard's heap); False where there is no glibc (nothing to do)."""
    if not _MALLOC_TRIM:
        try:
            _MALLOC_TRIM.append(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim)
        except (OSError, AttributeError):  # not glibc (macOS, musl): its allocator returns memory itself
            _MALLOC_TRIM.append(False)
    if not _MALLOC_TRIM[0]:
        return False
    _MALLOC_TRIM[0](0)
    return True


def resident_mb() -> float:
    """This process's resident memory in MB (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")
