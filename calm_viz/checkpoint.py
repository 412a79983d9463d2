"""Save and load a scheduler/estimator pair: safetensors weights + JSON metadata, validated.

A checkpoint ``PATH`` is a ``.safetensors`` file whose header metadata holds one JSON document
(``calm_viz`` key): the scenario with its full mixture and lambda, the network shapes, the training
config and seed, package versions and evaluation metrics. Loading never unpickles anything.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from .policies import LearnedScheduler, ResidualEstimator
from .scenarios import Scenario

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, or does not fit the scenario."""


@dataclass
class Pair:
    """A learned scheduler and estimator for one scenario, with their metadata."""

    scheduler: LearnedScheduler
    estimator: ResidualEstimator
    scenario: Scenario
    meta: dict = field(default_factory=dict)


def new_pair(scenario: Scenario, hidden: int = 64, layers: int = 2, e_scale=None, x_scale=None) -> Pair:
    """An untrained pair (its estimator equals the linear baseline)."""
    n = scenario.system.dim
    return Pair(LearnedScheduler(n, hidden, layers, e_scale), ResidualEstimator(scenario.system, scenario.noise, hidden, layers, x_scale),
                scenario, {})


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    try:
        pkg = version("calm_viz")
    except PackageNotFoundError:
        pkg = "unknown"
    return {"calm_viz": pkg, "torch": torch.__version__}


def save_pair(pair: Pair, path: str | os.PathLike) -> Path:
    """Write ``path`` (parents created). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"scheduler.{k}": v.detach().contiguous() for k, v in pair.scheduler.state_dict().items()}
    tensors.update({f"estimator.{k}": v.detach().contiguous() for k, v in pair.estimator.state_dict().items()})
    doc = {
        "format": FORMAT_VERSION,
        "scenario": pair.scenario.to_dict(),
        "networks": {
            "dim": pair.scenario.system.dim,
            "scheduler": {"hidden": pair.scheduler.hidden, "layers": pair.scheduler.layers},
            "estimator": {"hidden": pair.estimator.hidden, "layers": pair.estimator.layers},
        },
        "versions": _versions(),
        **{k: v for k, v in pair.meta.items() if k not in ("scenario", "networks", "format", "versions")},
    }
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={"calm_viz": json.dumps(doc)})
    os.replace(tmp, path)
    return path


def read_meta(path: str | os.PathLike) -> dict:
    """The JSON metadata of a checkpoint, without loading weights."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get("calm_viz")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} is not a readable safetensors file ({exc})") from None
    if raw is None:
        raise CheckpointError(f"checkpoint {str(path)!r} has no calm_viz metadata")
    try:
        doc = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has corrupt metadata ({exc})") from None
    if doc.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {str(path)!r} has format {doc.get('format')!r}, expected {FORMAT_VERSION}")
    return doc


def load_pair(path: str | os.PathLike, scenario: Scenario | None = None) -> Pair:
    """Load a pair; with ``scenario``, its system dimension must match (the weights of the
    estimator's mixture mean then come from the checkpoint, which is what it was trained with).
    """
    doc = read_meta(path)
    try:
        saved = Scenario.from_dict(doc["scenario"])
        net = doc["networks"]
        dim = int(net["dim"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has invalid metadata ({exc})") from None
    if scenario is not None and scenario.system.dim != dim:
        raise CheckpointError(f"checkpoint {str(path)!r} is for a {dim}-D system ({saved.system_name}), "
                              f"but scenario {scenario.name!r} is {scenario.system.dim}-D ({scenario.system_name})")
    if scenario is not None and scenario.system_name != saved.system_name:
        raise CheckpointError(f"checkpoint {str(path)!r} was trained on system {saved.system_name!r}, "
                              f"not {scenario.system_name!r}")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has corrupt weights ({exc})") from None
    pair = Pair(LearnedScheduler(dim, net["scheduler"]["hidden"], net["scheduler"]["layers"]),
                ResidualEstimator(saved.system, saved.noise, net["estimator"]["hidden"], net["estimator"]["layers"]),
                saved, {k: v for k, v in doc.items() if k not in ("format", "scenario", "networks")})
    for prefix, module in (("scheduler.", pair.scheduler), ("estimator.", pair.estimator)):
        part = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        expected = module.state_dict()
        missing = sorted(set(expected) - set(part))
        if missing:
            raise CheckpointError(f"checkpoint {str(path)!r} lacks {prefix}{missing[0]}")
        for k, v in part.items():
            if k not in expected or expected[k].shape != v.shape:
                want = tuple(expected[k].shape) if k in expected else "no such tensor"
                raise CheckpointError(f"checkpoint {str(path)!r}: {prefix}{k} has shape {tuple(v.shape)}, expected {want}")
            if not torch.isfinite(v).all():
                raise CheckpointError(f"checkpoint {str(path)!r}: {prefix}{k} contains NaN or inf")
        module.load_state_dict(part)
    pair.scheduler.eval()
    pair.estimator.eval()
    return pair
