"""``calm-viz reproduce``: every paper scenario, CALM against the baselines, on the same episodes.

For each paper scenario, on one set of seeded episodes (common random numbers):

* the pretrained CALM pair;
* the best event-triggered scheduler (tau swept) with the linear estimator;
* the best periodic scheduler (k = 1..10) with the linear estimator;
* the PPO scheduler trained against the fixed linear estimator (the paper's stage-one baseline);
* the threshold and periodic families with the CALM estimator held fixed (the paper's baseline comparison).

It prints one table with the paper's numbers beside ours, writes JSON and Markdown, and can export
the paper's figures (landscapes, trajectories, Pareto fronts) as standalone plotly HTML files.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .metrics import (EVAL_HORIZON, PERIODS, Costs, default_taus, error_extent, landscape, measure, pairs_front, measure_families,
                      visited_errors)
from .policies import LinearEstimator, PeriodicScheduler, ThresholdScheduler
from .baselines import family, offset_threshold
from .pretrained import find_pretrained, lambda_family, load_entry, load_index
from .presets import PAPER_RESULTS, PRESET_NAMES
from .scenarios import get_scenario

TAU_POINTS = 60
"""Thresholds in each tau sweep (log grid, see metrics.default_taus)."""


POINT_KEYS = ("transmissions_mean", "transmissions_ci95", "cost_mean", "cost_ci95", "error_per_step")


def _row(costs: Costs, lam: float, i: int, calm: Costs, label: str | None = None) -> dict:
    """Policy ``i`` of ``costs`` at ``lam``, with the paired difference to the CALM pair."""
    summary = costs.summary(lam, i)
    row = {k: summary[k] for k in POINT_KEYS}
    row["minus_calm"] = costs.paired(lam, calm, i)
    if label is not None:
        row["param"] = f"{label}={float(costs.values[i]):.4g}"
    return row


def reproduce_scenario(name: str, episodes: int = 200, seed: int = 0, entries=None, *, scenario=None,
                       pair=None, pair_name: str = "") -> dict:
    """Every method on one scenario's episodes. ``scenario`` and ``pair`` (a user scenario and its
    trained pair) replace the preset ``name`` and its pretrained pair."""
    s = get_scenario(name) if scenario is None else scenario
    entries = load_index() if entries is None else entries
    if pair is None:
        entry = find_pretrained(s, entries=entries)
        if entry is None:
            raise ValueError(f"no pretrained CALM pair for {name}; run `calm-viz train --all` (or give --pair PATH)")
        pair, pair_name = load_entry(entry), entry["name"]
    lin = LinearEstimator(s.system, s.noise)
    kw = dict(episodes=episodes, seed=seed, horizon=EVAL_HORIZON)
    taus = default_taus(s, TAU_POINTS)
    lam = s.lam
    fronts: dict[str, Costs] = {}
    fronts["threshold_linear"], fronts["periodic_linear"] = measure_families(
        s, [(ThresholdScheduler, taus.astype(np.float32)), (PeriodicScheduler, np.asarray(PERIODS))], lin, **kw)
    fronts["threshold_calm_estimator"], fronts["periodic_calm_estimator"] = measure_families(
        s, [(ThresholdScheduler, taus.astype(np.float32)), (PeriodicScheduler, np.asarray(PERIODS))],
        pair.estimator, **kw)
    calm, _ = measure(s, pair.scheduler, pair.estimator, **kw)
    rows = {"calm": _row(calm, lam, 0, calm)}
    for key, label in (("threshold_linear", "tau"), ("periodic_linear", "k")):
        rows[key] = _row(fronts[key], lam, fronts[key].best(lam), calm, label)
    ppo = find_pretrained(s, kind="ppo-linear", entries=entries)
    if ppo is not None:
        rows["ppo_linear"] = _row(measure(s, load_entry(ppo).scheduler, lin, **kw)[0], lam, 0, calm)
    for key, label in (("threshold_calm_estimator", "tau"), ("periodic_calm_estimator", "k")):
        rows[key] = _row(fronts[key], lam, fronts[key].best(lam), calm, label)
    fitted = offset_threshold(s, seed=seed)
    fronts["offset_threshold"], _ = family(s, fitted.fit, episodes=episodes, seed=seed)
    rows["offset_threshold"] = _row(measure(s, fitted.scheduler, fitted.estimator, **kw)[0], lam, 0, calm)
    rows["offset_threshold"]["param"] = f"tau={fitted.tau:.4g}, from the {fitted.start}"
    paper = PAPER_RESULTS.get(name, {})
    calm_J = rows["calm"]["cost_mean"]
    out = {"scenario": name, "lam": lam, "system": s.system_name, "episodes": episodes, "seed": seed,
           "horizon": EVAL_HORIZON, "pretrained": pair_name, "rows": rows,
           "paper": {k: {"transmissions": v[0], "cost": v[1]} for k, v in paper.items()},
           "calm_over_best_threshold_linear": calm_J / rows["threshold_linear"]["cost_mean"],
           "calm_over_offset_threshold": calm_J / rows["offset_threshold"]["cost_mean"],
           "fronts": {k: _jsonable(f.front(lam)) for k, f in fronts.items()}}
    if "calm" in paper:
        out["calm_over_paper"] = calm_J / paper["calm"][1]
    return out


def _jsonable(d: dict) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


ROW_LABELS = {
    "calm": "CALM (the pair)",
    "offset_threshold": "offset + threshold (fitted, no learning)",
    "threshold_linear": "threshold + linear (best tau)",
    "periodic_linear": "periodic + linear (best k)",
    "ppo_linear": "PPO scheduler + linear (stage one)",
    "threshold_calm_estimator": "threshold + CALM estimator (best tau)",
    "periodic_calm_estimator": "periodic + CALM estimator (best k)",
    "calm_sweep": "CALM sweep (best pair of --sweep DIR)",
}


def _fmt(r: dict) -> tuple[str, str, str]:
    d = r["minus_calm"]
    diff = "" if d["diff_mean"] == 0 and d["diff_ci95"] == 0 else f"{d['diff_mean']:+.1f} ± {d['diff_ci95']:.1f}"
    return (f"{r['transmissions_mean']:.1f} ± {r['transmissions_ci95']:.1f}", f"{r['cost_mean']:.1f} ± {r['cost_ci95']:.1f}",
            diff)


def markdown(results: list[dict], meta: dict) -> str:
    lines = [f"Episodes: {meta['episodes']} per method (seed {meta['seed']}, {EVAL_HORIZON} steps, the same "
             f"episodes for every method); ± is the 95% Student-t interval; 'minus CALM' is the paired "
             f"per-episode difference to the CALM pair with its 95% interval (positive: CALM is better). "
             f"Paper numbers are single trajectories.", "",
             "| scenario | λ | method | transmissions | J_500 | J_500 minus CALM | paper tx | paper J_500 |",
             "|---|---|---|---|---|---|---|---|"]
    for res in results:
        for key, label in ROW_LABELS.items():
            if key not in res["rows"]:
                continue
            tx, J, diff = _fmt(res["rows"][key])
            param = res["rows"][key].get("param", "")
            paper_key = {"calm": "calm", "threshold_linear": "linear"}.get(key)
            p = res["paper"].get(paper_key) if paper_key else None
            ptx, pJ = (f"{p['transmissions']}", f"{p['cost']:.2f}") if p else ("", "")
            name = f"**{label}**" if key == "calm" else label
            lines.append(f"| {res['scenario']} | {res['lam']:g} | {name}{' (' + param + ')' if param else ''} "
                         f"| {tx} | {J} | {diff} | {ptx} | {pJ} |")
    lines += ["", "| scenario | CALM / paper CALM | CALM / best threshold+linear | CALM / offset+threshold | "
              "paper CALM / best threshold+linear |", "|---|---|---|---|---|"]
    for res in results:
        ratio = f"{res['calm_over_paper']:.3f}" if "calm_over_paper" in res else "(no paper number)"
        thr = res["rows"]["threshold_linear"]["cost_mean"]
        paper_vs = f"{res['paper']['calm']['cost'] / thr:.3f}" if "calm" in res["paper"] else ""
        lines.append(f"| {res['scenario']} | {ratio} | {res['calm_over_best_threshold_linear']:.3f} | "
                     f"{res['calm_over_offset_threshold']:.3f} | {paper_vs} |")
    return "\n".join(lines) + "\n"


def export_figures(results: list[dict], outdir: Path, seed: int = 0) -> list[Path]:
    """Standalone HTML per scenario: landscape with visited errors, one trajectory, Pareto fronts."""
    from . import figures

    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    entries = load_index()
    for res in results:
        s = get_scenario(res["scenario"])
        pair = load_entry(find_pretrained(s, entries=entries))
        _, rec = measure(s, pair.scheduler, pair.estimator, episodes=64, seed=seed)
        dims = (0, 1)
        extent = error_extent(rec, dims)
        land = landscape(pair.scheduler, extent=extent, resolution=121, dims=dims, dim=s.system.dim)
        fig = figures.landscape_figure(land, visited_errors(rec, 3000), labels=s.system.state_labels,
                                       mode_weights=s.noise.weights.tolist(),
                                       title=f"{s.name}: scheduling landscape (red transmit, cyan silent)")
        written.append(_write(fig, outdir / f"{s.name}-landscape.html"))
        ep = rec.episode(0)
        fig = figures.trajectory_figure(ep.x[:, 0], ep.xhat[:, 0], ep.delta[:, 0], labels=s.system.state_labels,
                                        title=f"{s.name}: one episode, {int(ep.delta.sum())} transmissions")
        written.append(_write(fig, outdir / f"{s.name}-trajectory.html"))
        curves = [dict(name=f"{k.replace('_', ' ')}", transmissions=f["transmissions_mean"], cost=f["cost_mean"],
                       dash="dot" if "periodic" in k else "solid") for k, f in res["fronts"].items()]
        sweep = calm_front(s, entries, episodes=64, seed=seed)
        if sweep is not None:
            curves.append(dict(name="CALM (λ sweep)", transmissions=sweep["transmissions"], cost=sweep["cost"],
                               labels=[f"trained at λ={v:g}" for v in sweep["value"]], color="black"))
        points = [dict(name="CALM pair", transmissions=res["rows"]["calm"]["transmissions_mean"],
                       cost=res["rows"]["calm"]["cost_mean"])]
        if "calm" in res["paper"]:
            points.append(dict(name="paper CALM", transmissions=res["paper"]["calm"]["transmissions"],
                               cost=res["paper"]["calm"]["cost"], symbol="x"))
        fig = figures.pareto_figure(curves, points, title=f"{s.name}: J_500 (λ = {s.lam:g}) against transmissions")
        written.append(_write(fig, outdir / f"{s.name}-pareto.html"))
    return written


def calm_front(scenario, entries=None, episodes: int = 100, seed: int = 0) -> dict | None:
    """CALM's own Pareto front: every pretrained pair of this system and mixture (trained at its own
    lambda), evaluated at ``scenario``'s lambda on common episodes. None when fewer than two exist.
    """
    family = lambda_family(scenario, entries)
    if len(family) < 2:
        return None
    costs = pairs_front(scenario, [load_entry(e) for e in family], [e["lam"] for e in family],
                        episodes=episodes, seed=seed)
    front = costs.front(scenario.lam)
    return {"value": front["value"], "transmissions": front["transmissions_mean"], "cost": front["cost_mean"],
            "cost_ci95": front["cost_ci95"], "episodes": episodes, "seed": seed}


def _write(fig, path: Path) -> Path:
    fig.write_html(str(path), include_plotlyjs=True, full_html=True)
    return path


def add_sweep_front(res: dict, directory, episodes: int = 200, seed: int = 0) -> dict:
    """Add a sweep directory's pairs on this scenario's system and mixture (``calm-viz sweep``, any
    lambda) to ``res``: the front ``fronts["calm_sweep"]`` at the scenario's lambda on the same episodes,
    and the best of them as ``rows["calm_sweep"]`` (paired with the CALM pair)."""
    from .sweep import front_entries

    s = get_scenario(res["scenario"])
    family = front_entries(directory, s)
    res["sweep"] = {"directory": str(directory), "pairs": [e["name"] for e in family]}
    if not family:
        return res
    kw = dict(episodes=episodes, seed=seed, horizon=EVAL_HORIZON)
    costs = pairs_front(s, [load_entry(e) for e in family], [e["lam"] for e in family], **kw)
    pair = load_entry(find_pretrained(s))
    calm, _ = measure(s, pair.scheduler, pair.estimator, **kw)
    res["fronts"]["calm_sweep"] = _jsonable(costs.front(s.lam))
    res["rows"]["calm_sweep"] = _row(costs, s.lam, costs.best(s.lam), calm, "trained at lam")
    return res


def run(scenarios=PRESET_NAMES, episodes: int = 200, seed: int = 0, out: Path | None = None,
        figures_dir: Path | None = None, quiet: bool = False, sweep: Path | None = None) -> list[dict]:
    t0 = time.perf_counter()
    entries = load_index()
    results = []
    for name in scenarios:
        res = reproduce_scenario(name, episodes, seed, entries)
        if sweep is not None:
            add_sweep_front(res, sweep, episodes, seed)
        results.append(res)
        if not quiet:
            print(console_block(res), flush=True)
    meta = {"episodes": episodes, "seed": seed, "seconds": round(time.perf_counter() - t0, 1)}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "reproduce.json", "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=1)
        (out / "reproduce.md").write_text(markdown(results, meta))
        if not quiet:
            print(f"wrote {out / 'reproduce.json'} and {out / 'reproduce.md'}")
    if figures_dir is not None:
        paths = export_figures(results, figures_dir, seed)
        if not quiet:
            print(f"wrote {len(paths)} figures to {figures_dir}")
    return results


def console_block(res: dict) -> str:
    lines = [f"== {res['scenario']} (lambda {res['lam']:g}, {res['episodes']} episodes, seed {res['seed']})"]
    for key, label in ROW_LABELS.items():
        if key in res["rows"]:
            r = res["rows"][key]
            tx, J, diff = _fmt(r)
            diff = f"minus CALM {diff}" if diff else ""
            lines.append(f"   {label:<40} tx {tx:>14}   J_500 {J:>18}  {diff:<26} {r.get('param', '')}")
    for k, v in res["paper"].items():
        lines.append(f"   {'paper ' + k:<40} tx {v['transmissions']:>14}   J_500 {v['cost']:>18.2f}")
    if "calm_over_paper" in res:
        lines.append(f"   CALM / paper CALM = {res['calm_over_paper']:.3f}")
    lines.append(f"   CALM / best threshold+linear = {res['calm_over_best_threshold_linear']:.3f}")
    lines.append(f"   CALM / offset+threshold = {res['calm_over_offset_threshold']:.3f}")
    return "\n".join(lines)


def run_file(scenario, pair, pair_name: str, episodes: int = 200, seed: int = 0, out: Path | None = None) -> dict:
    """The table for a user's scenario (not a preset) and its trained pair, printed and, with ``out``,
    written as ``reproduce-NAME.md`` and ``reproduce-NAME.json``."""
    res = reproduce_scenario(scenario.name, episodes, seed, [], scenario=scenario, pair=pair, pair_name=pair_name)
    print(console_block(res), flush=True)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        meta = {"episodes": episodes, "seed": seed}
        (out / f"reproduce-{scenario.name}.md").write_text(markdown([res], meta))
        with open(out / f"reproduce-{scenario.name}.json", "w") as f:
            json.dump({"meta": meta, "results": [res]}, f, indent=1)
    return res
