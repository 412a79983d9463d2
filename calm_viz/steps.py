"""Step functions named by import path: the one loader, with the trust check.

A nonlinear system's definition names its batched step ``package.module:function``
(:func:`calm_viz.systems.function_system`). Building the system imports that module and calls the
function: it runs code. So every definition read from data goes through :func:`check_trusted`, and
every step is loaded by :func:`load_step`:

* **Trusted everywhere**: the step functions calm_viz ships (:data:`STEP_FUNCTIONS`, an explicit list:
  no other callable of calm_viz can be named), those in ``$CALM_VIZ_TRUSTED_STEPS`` (comma-separated
  ``module:function``, each exactly), and those registered in this process (:func:`trust_step`).
* **A scenario file vouches for its own step** (``--scenario-file``, :func:`~calm_viz.scenarios.load_scenario_file`,
  :func:`~calm_viz.scenarios.scenario_from_doc`): the user gave it; reading it says so once (a warning
  naming the function) and runs it.
* **Anything else is refused before importing**: a checkpoint's scenario record, a sweep folder's rows,
  the pretrained index. The error names the function and the two ways to trust it.

:func:`load_step` imports the module and calls the step once on a small batch in a helper thread:
an import that fails (any exception, ``sys.exit`` included) is a :class:`SystemError_` naming the
function, and one that takes longer than :data:`STEP_LOAD_TIMEOUT_S` (a module that blocks) is given
up with an error instead of hanging calm-viz (the thread is left behind, as a daemon).

Torch-free: the probe's inputs come from the caller.
"""

from __future__ import annotations

import importlib
import os
import threading
import warnings
from typing import Any, Callable

STEP_FUNCTIONS = frozenset({"calm_viz.systems:van_der_pol_step"})
"""The step functions calm_viz ships: a checkpoint, a sweep row or the index may name these."""
TRUSTED_ENV = "CALM_VIZ_TRUSTED_STEPS"
"""Comma-separated ``module:function`` names of further step functions any source may name."""
STEP_LOAD_TIMEOUT_S = 30.0
"""Importing a step's module and its first call may take this long before it is given up."""

_REGISTERED: set[str] = set()
"""Step functions trusted in this process (:func:`trust_step`)."""
_ANNOUNCED: set[str] = set()
"""Step functions a scenario file has run, announced once each."""


class SystemError_(ValueError):
    """A system definition that cannot be built (the message names the field)."""


def trusted_steps() -> frozenset[str]:
    """Every step function any source may name: shipped, ``$CALM_VIZ_TRUSTED_STEPS``, registered."""
    extra = {p.strip() for p in os.environ.get(TRUSTED_ENV, "").split(",") if p.strip()}
    return STEP_FUNCTIONS | extra | _REGISTERED


def spec_is_trusted(spec) -> bool:
    """Whether a system definition loads without a scenario file to vouch for it: linear, or a step
    function that passes :func:`check_trusted`."""
    if not isinstance(spec, dict) or spec.get("kind") != "nonlinear":
        return True
    try:
        check_trusted(spec.get("function"))
    except SystemError_:
        return False
    return True


def trust_step(path: str) -> None:
    """Trust the step function ``module:function`` in this process (every source may name it)."""
    _check_path(path)
    _REGISTERED.add(path)


def _check_path(path) -> None:
    if not isinstance(path, str) or path.count(":") != 1 or not all(
            part and all(p.isidentifier() for p in part.split(".")) for part in path.split(":")):
        raise SystemError_(f"system.function must be 'package.module:function', got {str(path)[:80]!r}")


def check_trusted(path, vouched_by: str | None = None) -> None:
    """Refuse the step ``path`` unless it is trusted (:func:`trusted_steps`) or ``vouched_by`` (the
    scenario file that defines it, which then says once that it runs code)."""
    _check_path(path)
    if path in trusted_steps():
        return
    if vouched_by is None:
        raise SystemError_(
            f"system.function {path!r} is not a trusted step function: loading it would import and run that code. "
            f"Give the scenario file that defines it (--scenario-file), or trust it with {TRUSTED_ENV}={path}")
    if path not in _ANNOUNCED:
        _ANNOUNCED.add(path)
        warnings.warn(f"runs code: its system imports {path.partition(':')[0]!r} and calls {path!r} "
                      "(give only scenario files you trust)", stacklevel=3)


def load_step(path: str, probe: Callable[[Callable], Any]) -> tuple[Callable, Any]:
    """``(function, probe(function))``: the step named ``path``, imported and checked by ``probe`` in a
    helper thread bounded by :data:`STEP_LOAD_TIMEOUT_S`; every failure is one :class:`SystemError_`."""
    _check_path(path)
    module, _, attr = path.partition(":")
    out: dict = {"phase": "importing its module"}

    def run() -> None:
        try:
            fn = getattr(importlib.import_module(module), attr)
            if not callable(fn):
                raise SystemError_(f"system.function {path!r} is not callable")
            out["phase"] = "making its first call"
            out["value"] = (fn, probe(fn))
        except SystemError_ as exc:
            out["error"] = str(exc)
        except (ImportError, AttributeError) as exc:
            out["error"] = f"system.function {path!r} cannot be imported ({_line(exc)})"
        except SystemExit as exc:
            out["error"] = f"system.function {path!r} called sys.exit({exc.code!r}) while {out['phase']}"
        except BaseException as exc:  # noqa: BLE001 - the user's module: report, do not crash
            out["error"] = f"system.function {path!r} failed while {out['phase']}: {type(exc).__name__}: {_line(exc)}"

    thread = threading.Thread(target=run, name=f"calm-viz-load-{attr}", daemon=True)
    thread.start()
    thread.join(STEP_LOAD_TIMEOUT_S)
    if thread.is_alive():
        raise SystemError_(f"system.function {path!r} did not finish {out['phase']} within {STEP_LOAD_TIMEOUT_S:g} s "
                           "(does it block?); given up")
    if "error" in out:
        raise SystemError_(out["error"])
    return out["value"]


def _line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:200]
