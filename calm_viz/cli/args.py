"""What every sub-command shares: the user-error type, the flags' limits and argparse types, and the
scenario flags (``--scenario NAME`` or ``--scenario-file PATH`` and their overrides).

Torch-free, like every module of :mod:`calm_viz.cli` at import time.
"""

from __future__ import annotations

import argparse
import json
import sys

from ..config import INT_MAX, LAM, LAM_MAX, Bound
from ..presets import PRESET_NAMES


class CliError(Exception):
    """A user error: printed as one message, exit status 2."""


EPISODES_MAX = 10_000
"""--episodes, --eval-episodes: at most this many episodes."""
HORIZON_MAX = 10_000
"""--horizon: at most this many steps."""
EPISODE_STEPS_MAX = 2_000_000
"""--episodes x --horizon: at most this many simulated steps in one evaluation (memory)."""
NOISE_JSON_MAX_CHARS = 100_000
"""--noise: at most this many characters ..."""
NOISE_JSON_MAX_DEPTH = 8
"""... nested at most this deep (a mixture needs 3 levels of lists inside the object)."""
_INT_LIMITS = {"--episodes": EPISODES_MAX, "--eval-episodes": EPISODES_MAX, "--horizon": HORIZON_MAX,
               "--threads": 256, "--jobs": 64}
"""Upper bounds of integer flags; any other integer flag takes at most INT_MAX."""


def positive_int(flag: str, maximum: int | None = None):
    """An argparse type: an integer in 1..maximum (the flag's limit); the error names the flag and range."""
    return Bound(int, 1, maximum or _INT_LIMITS.get(flag, INT_MAX)).argtype(flag)


WEIGHT = Bound(float, 0.0, LAM_MAX)
"""A mixture weight on the command line (the weights are normalised afterwards)."""


def parse_noise_json(text: str) -> dict:
    """``--noise`` text -> a JSON object, with size and nesting limits checked before parsing
    (``json`` itself would recurse on 5000 nested brackets)."""
    if len(text) > NOISE_JSON_MAX_CHARS:
        raise ValueError(f"--noise is {len(text)} characters; at most {NOISE_JSON_MAX_CHARS}")
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > NOISE_JSON_MAX_DEPTH:
                raise ValueError(f"--noise is nested more than {NOISE_JSON_MAX_DEPTH} levels deep")
        elif ch in "]}":
            depth -= 1
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"--noise is not valid JSON ({exc})") from None
    except ValueError as exc:  # an integer beyond Python's digit limit, NaN, Infinity
        raise ValueError(f"--noise: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError('--noise must be a JSON object {"weights", "means", "covs"}')
    return doc


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number --noise accepts (use finite numbers)")


def add_scenario_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """--scenario NAME or --scenario-file PATH (one is required when ``required``), and overrides."""
    p.add_argument("--scenario", default=None, metavar="NAME",
                   help=f"a paper preset: {', '.join(PRESET_NAMES)}")
    p.add_argument("--scenario-file", default=None, metavar="PATH",
                   help="your own system, noise and lambda: a .toml or .json scenario file (docs/scenario-files.md)")
    p.set_defaults(scenario_required=required)
    p.add_argument("--lam", type=LAM.argtype("--lam"), default=None, help="override lambda (>= 0)")
    p.add_argument("--weights", type=WEIGHT.argtype("--weights"), nargs="+", default=None, metavar="W",
                   help="override the mixture weights (one per mode, normalised)")
    p.add_argument("--system", default=None, help="override the system (e.g. vdp-literal for the paper's printed VdP)")
    p.add_argument("--noise", default=None, metavar="JSON",
                   help='override the whole mixture: {"weights": [...], "means": [[...]], "covs": [[[...]]]}')


def scenario_from_args(args, default=None):
    """The scenario the arguments name (a preset or a file, else ``default`` if given) with its
    overrides; CliError on bad input."""
    import warnings

    from ..scenarios import get_scenario, load_scenario_file
    if args.scenario is not None and args.scenario_file is not None:
        raise CliError("give --scenario or --scenario-file, not both")
    if args.scenario is None and args.scenario_file is None and default is None:
        raise CliError(f"give --scenario NAME ({', '.join(PRESET_NAMES)}) or --scenario-file PATH")
    if args.scenario is not None and args.scenario not in PRESET_NAMES:
        raise CliError(f"unknown scenario {args.scenario!r}; valid: {', '.join(PRESET_NAMES)} (or --scenario-file PATH)")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if args.scenario is None:  # a file, or the default
                if args.system is not None:
                    raise ValueError("--system overrides a preset's system (--scenario NAME); a scenario file "
                                     "or a pretrained pair defines its own")
                scenario = load_scenario_file(args.scenario_file) if args.scenario_file is not None else default
                if args.lam is not None:
                    scenario = scenario.with_lam(args.lam)
            else:
                scenario = get_scenario(args.scenario, lam=args.lam, system=args.system)
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr)
        if args.noise is not None:
            from dataclasses import replace

            from ..noise import GaussianMixture
            doc = parse_noise_json(args.noise)  # size and nesting limits, then json
            noise = GaussianMixture.from_dict(doc)
            if noise.dim != scenario.system.dim:
                raise ValueError(f"--noise has dimension {noise.dim}, the system has {scenario.system.dim}")
            scenario = replace(scenario, noise=noise)
        return scenario if args.weights is None else scenario.with_weights(args.weights)
    except ValueError as exc:
        raise CliError(str(exc)) from None
