"""The checkpoint file: safetensors tensors plus one JSON metadata document, validated, checksummed,
never unpickled.

A checkpoint ``PATH`` is a ``.safetensors`` file whose header metadata holds one JSON document
(``calm_viz`` key). :func:`write_checkpoint` writes a uniquely named temporary file, fsyncs it and
renames it into place; :func:`read_meta` reads and validates the document (:func:`validate_meta`:
structure and :data:`LIMITS`, before any network is built); :func:`read_tensors` verifies the
tensors against the document's SHA-256 :func:`checksum`; :func:`load_part` builds one network and loads its
tensors, checking names, shapes, dtypes and values before the network is allocated. A NaN or infinite
number anywhere in the document or the tensors is refused (:func:`non_finite_field`; the format-3
checksum covers the document too, but catches corruption, not a file rewritten with its checksum
recomputed). What the document holds for each kind of pair is
written by :func:`calm_viz.checkpoint.save_pair` and :func:`calm_viz.conditioned.save_conditioned`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
import tempfile
from pathlib import Path
from typing import Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from .config import ESTIMATOR_INPUTS, HIDDEN, LAYERS
from .systems import DIM

FORMAT_VERSION = 3
"""3: the checksum covers the metadata document too. 2 (read only): system definition inline, estimator
inputs and a checksum of the tensors alone. 1 (read only): named systems, no checksum."""
READ_FORMATS = (1, 2, FORMAT_VERSION)
"""The formats :func:`read_meta` accepts (an integer: ``true`` is not 1)."""
LIMITS = {"hidden": HIDDEN, "layers": LAYERS, "dim": DIM, "gate_hidden": HIDDEN, "gate_layers": LAYERS}
"""Allowed ranges of the network sizes in checkpoint metadata (checked before allocating)."""
MAX_EXPERTS = 70
"""A conditioned pair's gate chooses among at most this many experts (2 + modes)."""
MAX_FILE_BYTES = 256 << 20
"""Checkpoints larger than this are refused."""
OPTIONAL_TENSORS = ("scheduler.quad", "estimator.age_offset", "estimator.x_seen")
"""Tensors added in format 2; a format-1 file lacks them and they keep their neutral (zero) values."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, or does not fit the scenario."""


def versions() -> dict:
    """The package versions a checkpoint records."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        pkg = version("calm_viz")
    except PackageNotFoundError:
        pkg = "unknown"
    return {"calm_viz": pkg, "torch": torch.__version__}


def checksum(tensors: dict[str, torch.Tensor], doc: dict | None = None) -> str:
    """SHA-256 over the tensors' names, dtypes, shapes and bytes, in name order, then (``doc`` given:
    format 3) the metadata document without its ``checksum`` field as canonical JSON. Format 2 files
    carry the checksum of the tensors alone."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    if doc is not None:
        h.update(b"metadata|" + canonical_json({k: v for k, v in doc.items() if k != "checksum"}).encode())
    return h.hexdigest()


def canonical_json(doc) -> str:
    """``doc`` as the one JSON text the checksum reads: sorted keys, no spaces, ASCII."""
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def _kind(path: Path) -> str | None:
    """'a symlink', 'a FIFO', ... for a path that is not a regular file (None if it is one or is absent)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISREG(mode):
        return None
    return {stat.S_ISDIR(mode): "a directory", stat.S_ISFIFO(mode): "a FIFO", stat.S_ISSOCK(mode): "a socket",
            stat.S_ISCHR(mode): "a character device", stat.S_ISBLK(mode): "a block device"}.get(True, "not a regular file")


RESERVED = ("scenario", "networks", "format", "versions", "checksum", "kind", "box", "experts")
"""Metadata keys the checkpoint itself writes (a pair's ``meta`` cannot override them)."""


def write_checkpoint(tensors: dict[str, torch.Tensor], doc: dict, path: str | os.PathLike, *,
                     overwrite: bool = True) -> Path:
    """Write ``tensors`` with the JSON ``doc`` (its ``format``: :data:`FORMAT_VERSION`, or 2 for a
    checksum of the tensors alone; the checksum is added here) to ``path`` as :func:`save_pair` describes."""
    path = Path(path)
    kind = _kind(path)
    if kind is not None:
        raise CheckpointError(f"checkpoint {str(path)!r} is {kind}; give a regular file path")
    if path.exists() and not overwrite:
        raise CheckpointError(f"checkpoint {str(path)!r} exists; pass --force (overwrite=True) to replace it")
    for name, t in tensors.items():
        if not torch.isfinite(t).all():
            raise CheckpointError(f"refusing to save {str(path)!r}: tensor {name} contains NaN or inf")
    try:
        doc = json.loads(json.dumps({k: v for k, v in doc.items() if k != "checksum"}, allow_nan=False))
    except ValueError as exc:
        raise CheckpointError(f"refusing to save {str(path)!r}: metadata holds NaN or inf ({exc})") from None
    meta = json.dumps({**doc, "checksum": checksum(tensors, doc if doc.get("format") != 2 else None)})
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={"calm_viz": meta})
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _open_checked(path: Path) -> None:
    if not os.path.lexists(path):
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    target = Path(os.path.realpath(path))
    if not target.exists():
        raise CheckpointError(f"checkpoint {str(path)!r} is a symbolic link to a missing file")
    kind = _kind(target)
    if kind is not None:
        raise CheckpointError(f"checkpoint {str(path)!r} is {kind}, not a regular file")
    if target.stat().st_size > MAX_FILE_BYTES:
        raise CheckpointError(f"checkpoint {str(path)!r} is larger than {MAX_FILE_BYTES >> 20} MiB")


def read_meta(path: str | os.PathLike) -> dict:
    """The JSON metadata of a checkpoint, without loading weights (validated, see :func:`validate_meta`)."""
    path = Path(path)
    _open_checked(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get("calm_viz")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} is not a readable safetensors file ({_short(exc)})") from None
    if raw is None:
        raise CheckpointError(f"checkpoint {str(path)!r} has no calm_viz metadata")
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has corrupt metadata ({_short(exc)})") from None
    bad = non_finite_field(doc)
    if bad is not None:
        raise CheckpointError(f"checkpoint {str(path)!r}: metadata field {bad[0]} is {bad[1]}; a checkpoint holds "
                              f"finite numbers only")
    validate_meta(doc, str(path))
    return doc


def non_finite_field(doc) -> tuple[str, float] | None:
    """``(dotted path, value)`` of the first NaN or infinite number in a JSON document (json.loads reads
    ``NaN``, ``Infinity`` and ``1e400`` as such), or None. Iterative: any nesting depth json.loads took."""
    stack = [("", doc)]
    while stack:
        where, node = stack.pop()
        if isinstance(node, float) and not math.isfinite(node):
            return where or "(the document)", node
        if isinstance(node, dict):
            stack.extend((f"{where}.{k}" if where else str(k), v) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((f"{where}[{i}]", v) for i, v in enumerate(node))
    return None


def _short(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:200]


def _int_in(value, name: str, where: str) -> int:
    try:
        return LIMITS[name.rsplit(".", 1)[-1]].check(f"networks.{name}", value)
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {where!r}: {exc}"[:300]) from None


def validate_meta(doc, where: str = "checkpoint") -> None:
    """Check the metadata's structure and ranges before anything is built (CheckpointError names the field)."""
    if not isinstance(doc, dict):
        raise CheckpointError(f"checkpoint {where!r}: metadata must be a JSON object, got {type(doc).__name__}")
    fmt = doc.get("format")
    if type(fmt) is not int or fmt not in READ_FORMATS:
        raise CheckpointError(f"checkpoint {where!r}: metadata field 'format' must be one of the integers "
                              f"{', '.join(map(str, READ_FORMATS))}, got {str(fmt)[:40]!r}")
    net = doc.get("networks")
    if not isinstance(net, dict):
        raise CheckpointError(f"checkpoint {where!r}: metadata field 'networks' must be an object")
    _int_in(net.get("dim"), "dim", where)
    for part in ("scheduler", "estimator"):
        sub = net.get(part)
        if not isinstance(sub, dict):
            raise CheckpointError(f"checkpoint {where!r}: metadata field 'networks.{part}' must be an object")
        _int_in(sub.get("hidden"), f"{part}.hidden", where)
        _int_in(sub.get("layers"), f"{part}.layers", where)
    inputs = net["estimator"].get("inputs", "paper")
    if inputs not in ESTIMATOR_INPUTS or inputs == "auto":
        raise CheckpointError(f"checkpoint {where!r}: networks.estimator.inputs must be one of age, paper, bounded, "
                              f"got {str(inputs)[:40]!r}")
    if not isinstance(doc.get("scenario"), dict):
        raise CheckpointError(f"checkpoint {where!r}: metadata field 'scenario' must be an object")
    if doc.get("kind") == "conditioned":
        heads, experts = net.get("heads"), net.get("experts")
        if not isinstance(heads, dict):
            raise CheckpointError(f"checkpoint {where!r}: metadata field 'networks.heads' must be an object")
        _int_in(heads.get("hidden"), "heads.hidden", where)
        for key in ("gate_hidden", "gate_layers"):  # absent in checkpoints from before the wider gate
            if key in heads:
                _int_in(heads[key], f"heads.{key}", where)
        if not (isinstance(experts, list) and 1 <= len(experts) <= MAX_EXPERTS and all(isinstance(e, str) for e in experts)):
            raise CheckpointError(f"checkpoint {where!r}: networks.experts must be a list of 1..{MAX_EXPERTS} names")
        if not isinstance(doc.get("box"), dict):
            raise CheckpointError(f"checkpoint {where!r}: metadata field 'box' must be an object")
    if doc["format"] >= 2 and not isinstance(doc.get("checksum"), str):
        raise CheckpointError(f"checkpoint {where!r}: metadata field 'checksum' is missing")


def read_tensors(path: Path, doc: dict) -> dict[str, torch.Tensor]:
    """The checkpoint's tensors, verified against the checksum in its metadata (format 3: of the
    tensors and the metadata; format 2: of the tensors); all finite."""
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has corrupt weights ({_short(exc)})") from None
    if "checksum" in doc and checksum(tensors, doc if doc["format"] >= 3 else None) != doc["checksum"]:
        what = "weights or metadata" if doc["format"] >= 3 else "weights"
        raise CheckpointError(f"checkpoint {str(path)!r} fails its checksum: the {what} were changed or corrupted")
    for name in sorted(tensors):
        if not torch.isfinite(tensors[name]).all():
            raise CheckpointError(f"checkpoint {str(path)!r}: tensor {name} contains NaN or inf; a checkpoint holds "
                                  f"finite weights only")
    return tensors


def load_part(path: Path, prefix: str, build: Callable[[], torch.nn.Module], tensors: dict) -> torch.nn.Module:
    """``build()``'s module with its state from the tensors named ``prefix...``, checking names, shapes,
    dtypes and values first, against a skeleton built on the meta device: the sizes the metadata
    declares are allocated only once the file's tensors fit them."""
    part = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    with torch.device("meta"):
        expected = build().state_dict()
    missing = sorted(k for k in set(expected) - set(part) if prefix + k not in OPTIONAL_TENSORS)
    if missing:
        raise CheckpointError(f"checkpoint {str(path)!r} lacks {prefix}{missing[0]}")
    for k, v in part.items():
        if k not in expected or expected[k].shape != v.shape:
            want = tuple(expected[k].shape) if k in expected else "no such tensor"
            raise CheckpointError(f"checkpoint {str(path)!r}: {prefix}{k} has shape {tuple(v.shape)}, expected {want}")
        if v.dtype != expected[k].dtype:
            raise CheckpointError(f"checkpoint {str(path)!r}: {prefix}{k} has dtype {v.dtype}, expected {expected[k].dtype}")
    if "e_scale" in part and not (part["e_scale"] > 0).all() or "x_scale" in part and not (part["x_scale"] > 0).all():
        raise CheckpointError(f"checkpoint {str(path)!r}: {prefix}e_scale/x_scale must be positive")
    module = build()
    module.load_state_dict({**module.state_dict(), **part})
    return module
