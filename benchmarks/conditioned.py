"""The conditioned pairs on settings they never saw: J_500 against the best simple answer there.

For each shipped conditioned pair (or those named), at 25 held-out settings drawn from its box with
``calm_viz.heldout.HELDOUT_SEED`` and at every shipped dedicated pair's setting inside the box: the
conditioned pair bound at the setting, offset + threshold fitted at that setting, and the dedicated
pair where one ships, on the same episodes (seed 0, 1000 by default). The ratio is J(conditioned) /
min(J(offset + threshold), J(dedicated)); the interval is that of the paired difference to that best.

    python benchmarks/conditioned.py                       # every system, 1000 episodes
    python benchmarks/conditioned.py --only vdp-2mode --episodes 200 --rows
    python benchmarks/conditioned.py --only pendulum-2mode --set eleventh --episodes 4000 --episode-seed 1
    python benchmarks/conditioned.py --refine              # also refined at each setting (a second line per system)
    python benchmarks/conditioned.py --refine --set third   # another held-out set (heldout.HELDOUT_SEEDS)
    python benchmarks/conditioned.py --refine quick         # refine.quick_refined_at instead (under a second)
    python benchmarks/conditioned.py --refine fast          # refine.fast_polished_at: the dashboard's second paint
    python benchmarks/conditioned.py --refine dashboard     # refine.settled_at: what the dashboard ends on
    python benchmarks/conditioned.py --vertices --refine    # the corners of the weights (one mode alone), 3 lambdas
    python benchmarks/conditioned.py --vertices --vertex-lams 0.15 0.4 0.65 0.8 0.95 --refine quick   # other lambdas
    python benchmarks/conditioned.py --checkpoint runs/mine.safetensors --rows   # your own conditioned pair

``--checkpoint`` checks a conditioned pair that is not shipped (one trained from a scenario file with
``calm-viz train --conditioned``) at held-out settings of its own box, against offset + threshold
fitted there (a pair of your own has no dedicated pairs beside it); its training time is the
checkpoint's ``train_seconds``.
"""

from __future__ import annotations

import argparse
import time

import torch

from calm_viz import pretrained
from calm_viz.checkpoint import load_conditioned
from calm_viz.heldout import (HELDOUT_SEED, HELDOUT_SEEDS, HELDOUT_SETTINGS, HELDOUT_VERTEX_LAMS, VERTEX_LAMS, check,
                              heldout_settings, summary, vertex_settings)


def settings_for(entry: dict, box, count: int, seed: int = HELDOUT_SEED, dedicated: bool = True,
                 vertices: bool = False, vertex_lams: tuple[float, ...] = VERTEX_LAMS) -> list:
    drawn = vertex_settings(box, vertex_lams) if vertices else heldout_settings(box, count, seed)
    out = [(lam, w, "vertex" if vertices else "held-out", None) for lam, w in drawn]
    for ded, ref in pretrained.dedicated_in(box, pretrained.entry_scenario(entry)) if dedicated else ():
        out.append((ref.lam, tuple(ref.noise.weights.tolist()), ded["name"], pretrained.load_entry(ded)))
    return out


def pairs(args):
    """(name, index entry or None, conditioned pair or None) for each pair to check: the checkpoints
    given, else the shipped pairs of the presets named (all by default)."""
    if args.checkpoint:
        for path in args.checkpoint:
            yield path, None, load_conditioned(path)
        return
    index = pretrained.load_index()
    for preset in args.only or list(pretrained.CONDITIONED):
        entry = next((e for e in index if e.get("name") == pretrained.conditioned_name(preset)), None)
        yield preset, entry, None if entry is None else pretrained.load_conditioned_entry(entry)


def train_seconds(entry, pair) -> str:
    seconds = (entry or {}).get("train_seconds", getattr(pair, "meta", {}).get("train_seconds"))
    return "" if seconds is None else f"{float(seconds):.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="PRESET", help="presets of the pairs to check")
    ap.add_argument("--checkpoint", nargs="+", metavar="PATH", help="conditioned checkpoints to check instead of the shipped pairs")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--episode-seed", type=int, default=0,
                    help="seed of the episodes at each setting (default 0; another one checks a result on others)")
    ap.add_argument("--settings", type=int, default=HELDOUT_SETTINGS, help="held-out settings per system")
    ap.add_argument("--rows", action="store_true", help="print every setting")
    ap.add_argument("--settings-seed", type=int, default=HELDOUT_SEED,
                    help=f"seed of the held-out settings (default {HELDOUT_SEED}, heldout.HELDOUT_SEED)")
    ap.add_argument("--no-dedicated", action="store_true", help="held-out settings only")
    ap.add_argument("--set", choices=list(HELDOUT_SEEDS), default=None,
                    help="a held-out set by name (heldout.HELDOUT_SEEDS; all but the first: --no-dedicated)")
    ap.add_argument("--vertices", action="store_true",
                    help="the corners of the box's weights at 3 lambdas (heldout.vertex_settings) instead of drawn "
                         "settings, without the dedicated pairs' settings")
    ap.add_argument("--vertex-lams", type=float, nargs="+", default=list(VERTEX_LAMS), metavar="F",
                    help=f"with --vertices: where on the box's log-lambda range (0..1) the lambdas are (default "
                         f"{' '.join(map(str, VERTEX_LAMS))}; the held-out ones: "
                         f"{' '.join(map(str, HELDOUT_VERTEX_LAMS))})")
    ap.add_argument("--refine", nargs="?", const="full", choices=("full", "quick", "fast", "dashboard"), default=None,
                    help="also the pair refined at each setting, same episodes: refine.refined_at (full, the "
                         "default), refine.quick_refined_at (quick), refine.fast_polished_at (fast: the dashboard's "
                         "second paint) or refine.settled_at (dashboard: the quick refinement, the full one and the "
                         "better of the two, as the dashboard ends on it)")
    args = ap.parse_args()
    if args.set is not None:
        args.settings_seed, args.no_dedicated = HELDOUT_SEEDS[args.set], args.set != "first"
    torch.set_num_threads(1)
    print(f"| system | box | settings (held-out + dedicated) | worst ratio | median ratio | best ratio | "
          f"worst setting | train s | check s |")
    print("|---|---|---|---|---|---|---|---|---|")
    details = []
    for preset, entry, pair in pairs(args):
        if pair is None:
            print(f"| {preset} | no shipped conditioned pair | | | | | | | |")
            continue
        t0 = time.perf_counter()
        held_out = settings_for(entry, pair.box, args.settings, args.settings_seed,
                                entry is not None and not args.no_dedicated and not args.vertices, args.vertices,
                                tuple(args.vertex_lams))
        rows = check(pair, held_out, episodes=args.episodes, seed=args.episode_seed, refine=args.refine)
        sm = summary(rows)
        worst = max(rows, key=lambda r: r.ratio)
        held = sum(r.source in ("held-out", "vertex") for r in rows)
        print(f"| {preset} | {pair.box.describe()} | {held} + {len(rows) - held} | {sm['ratio_worst']:.4f} | "
              f"{sm['ratio_median']:.4f} | {sm['ratio_best']:.4f} | lambda {worst.lam:.3g}, w "
              f"({', '.join(f'{v:.2f}' for v in worst.weights)}): {worst.diff_mean:+.1f} ± {worst.diff_ci95:.1f} | "
              f"{train_seconds(entry, pair)} | {time.perf_counter() - t0:.0f} |", flush=True)
        if args.refine:
            sr = summary(rows, refined=True)
            w2 = max(rows, key=lambda r: r.ratio_refined)
            kept = sum(r.kept == "refined" for r in rows)
            how = {"full": "refined at each setting", "quick": "quick-refined at each setting",
                   "fast": "polished at each setting (refine.fast_polished_at, the dashboard's second paint)",
                   "dashboard": "as the dashboard ends at each setting (refine.settled_at)"}[args.refine]
            print(f"| {preset}, {how} ({kept}/{len(rows)} kept) | | | {sr['ratio_worst']:.4f} | "
                  f"{sr['ratio_median']:.4f} | {sr['ratio_best']:.4f} | lambda {w2.lam:.3g}, w "
                  f"({', '.join(f'{v:.2f}' for v in w2.weights)}) | | |", flush=True)
        details.append((preset, rows))
    if args.rows:
        for preset, rows in details:
            print(f"\n{preset}\n\n| lambda | weights | source | expert | J | offset + threshold | dedicated | ratio | "
                  f"diff to best (95%) |\n|---|---|---|---|---|---|---|---|---|")
            for r in rows:
                ded = "" if r.J_dedicated is None else f"{r.J_dedicated:.1f}"
                refined = "" if r.J_refined is None else f" refined ({r.kept} kept): {r.J_refined:.1f}, {r.ratio_refined:.4f}"
                print(f"| {r.lam:.4g} | ({', '.join(f'{v:.3f}' for v in r.weights)}) | {r.source} | {r.expert} | "
                      f"{r.J:.1f} | {r.J_offset:.1f} | {ded} | {r.ratio:.4f}{refined} | {r.diff_mean:+.1f} ± {r.diff_ci95:.1f} |")


if __name__ == "__main__":
    main()
