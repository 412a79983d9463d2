"""Save and load a scheduler/estimator pair: safetensors weights + JSON metadata, validated.

A checkpoint ``PATH`` is a ``.safetensors`` file whose header metadata holds one JSON document
(``calm_viz`` key): the scenario with its full system definition (matrices inline, or the import path
and arguments of a nonlinear step), mixture and lambda; the network shapes and the estimator's inputs;
the training config and seed; package versions; evaluation metrics; and a SHA-256 checksum of the
tensors and the metadata (format 3; format 2 files, read as before, checksum the tensors alone).
Loading never unpickles anything, validates the metadata against :data:`LIMITS` before
building any network, verifies the checksum, and rebuilds the system from its definition, so a pair
loads in a fresh process without any registration. Saving writes a uniquely named temporary file,
fsyncs it and renames it into place.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from .checkpoint_file import (FORMAT_VERSION, LIMITS, RESERVED, CheckpointError, _short, checksum, load_part,
                              read_meta, read_tensors, versions, write_checkpoint)
from .conditioned import from_checkpoint
from .policies import LearnedScheduler, Pair, ResidualEstimator
from .scenarios import Scenario
from .steps import SystemError_

def new_pair(scenario: Scenario, hidden: int = 64, layers: int = 2, e_scale=None, x_scale=None,
             inputs: str = "auto") -> Pair:
    """An untrained pair (its estimator equals the linear baseline)."""
    n = scenario.system.dim
    return Pair(LearnedScheduler(n, hidden, layers, e_scale),
                ResidualEstimator(scenario.system, scenario.noise, hidden, layers, x_scale, inputs), scenario, {})


def _tensors(pair: Pair) -> dict[str, torch.Tensor]:
    out = {f"scheduler.{k}": v.detach().contiguous() for k, v in pair.scheduler.state_dict().items()}
    out.update({f"estimator.{k}": v.detach().contiguous() for k, v in pair.estimator.state_dict().items()})
    return out


def save_pair(pair: Pair, path: str | os.PathLike, *, overwrite: bool = True) -> Path:
    """Write ``path`` (parents created) atomically: a unique temporary file, fsync, rename.

    ``overwrite=False`` refuses an existing file. Symlinks and other non-regular paths are refused.
    """
    tensors = _tensors(pair)
    doc = {
        "format": FORMAT_VERSION,
        "scenario": pair.scenario.to_dict(),
        "networks": {
            "dim": pair.scenario.system.dim,
            "scheduler": {"hidden": pair.scheduler.hidden, "layers": pair.scheduler.layers},
            "estimator": {"hidden": pair.estimator.hidden, "layers": pair.estimator.layers,
                          "inputs": pair.estimator.inputs},
        },
        "versions": versions(),
        **{k: v for k, v in pair.meta.items() if k not in RESERVED},
    }
    return write_checkpoint(tensors, doc, path, overwrite=overwrite)


def load_pair(path: str | os.PathLike, scenario: Scenario | None = None) -> Pair:
    """Load a pair; with ``scenario``, it must be for the same system (dimension and definition).

    A conditioned pair (:mod:`calm_viz.conditioned`) is bound at the scenario's lambda and weights
    (without a scenario, at those it was saved with); a setting outside its box is refused."""
    path = Path(path)
    doc = read_meta(path)
    saved = _saved_scenario(path, doc, scenario)
    tensors = read_tensors(path, doc)
    if doc.get("kind") == "conditioned":
        return from_checkpoint(path, doc, saved, tensors).at_scenario(scenario or saved, where=str(path))
    net = doc["networks"]
    sched_cfg, est_cfg = net["scheduler"], net["estimator"]
    scheduler = load_part(path, "scheduler.", lambda: LearnedScheduler(net["dim"], sched_cfg["hidden"],
                                                                       sched_cfg["layers"]), tensors)
    estimator = load_part(path, "estimator.", lambda: ResidualEstimator(
        saved.system, saved.noise, est_cfg["hidden"], est_cfg["layers"], inputs=est_cfg.get("inputs", "paper")), tensors)
    pair = Pair(scheduler, estimator, saved,
                {k: v for k, v in doc.items() if k not in ("format", "scenario", "networks", "checksum")})
    pair.scheduler.eval()
    pair.estimator.eval()
    return pair


def load_conditioned(path: str | os.PathLike, scenario: Scenario | None = None):
    """A conditioned pair's networks (:class:`calm_viz.conditioned.ConditionedPair`), unbound."""
    path = Path(path)
    doc = read_meta(path)
    if doc.get("kind") != "conditioned":
        raise CheckpointError(f"checkpoint {str(path)!r} holds a pair for one setting, not a conditioned pair")
    return from_checkpoint(path, doc, _saved_scenario(path, doc, scenario), read_tensors(path, doc))


def saved_scenario(path: str | os.PathLike) -> tuple[Scenario, str]:
    """(the scenario a checkpoint was trained for, its kind): a dedicated pair's own lambda and weights;
    a conditioned pair's reference scenario (it binds at any setting in its box). No weights are read."""
    path = Path(path)
    doc = read_meta(path)
    return _saved_scenario(path, doc, None), str(doc.get("kind", "calm"))


def _saved_scenario(path: Path, doc: dict, scenario: Scenario | None) -> Scenario:
    """The checkpoint's scenario record as a Scenario, checked against ``scenario``'s system."""
    spec = doc["scenario"].get("system_spec")
    given = scenario is not None and json.dumps(spec, sort_keys=True) == scenario.system.spec_key()
    try:
        saved = Scenario.from_dict(doc["scenario"]) if not given else _with_system(doc["scenario"], scenario)
    except SystemError_ as exc:  # its system definition: the field is named (an untrusted step is refused unrun)
        raise CheckpointError(f"checkpoint {str(path)!r}: {exc}") from None
    except (ValueError, TypeError, KeyError, RecursionError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has an invalid scenario record ({_short(exc)})") from None
    net = doc["networks"]
    dim = net["dim"]
    if saved.system.dim != dim:
        raise CheckpointError(f"checkpoint {str(path)!r}: networks.dim {dim} does not match its system's dimension "
                              f"{saved.system.dim}")
    if scenario is not None and scenario.system.dim != dim:
        raise CheckpointError(f"checkpoint {str(path)!r} is for a {dim}-D system ({saved.system_name}), "
                              f"but scenario {scenario.name!r} is {scenario.system.dim}-D ({scenario.system_name})")
    if scenario is not None and not scenario.same_system(saved):
        what = (f"system {saved.system_name!r}, not {scenario.system_name!r}" if saved.system_name != scenario.system_name
                else f"another definition of system {saved.system_name!r}")
        raise CheckpointError(f"checkpoint {str(path)!r} was trained on {what}")
    return saved


def _with_system(record: dict, scenario: Scenario) -> Scenario:
    """The saved scenario, on the given scenario's (identical) system: nothing is imported from the file."""
    from .noise import GaussianMixture
    return Scenario(str(record["name"]), scenario.system, GaussianMixture.from_dict(record["noise"]), record["lam"],
                    system_name=scenario.system_name)


