"""The shipped pretrained pairs: complete, consistent with their presets, and as good as they claim."""

import json
import math
from pathlib import Path

import pytest

from calm_viz.metrics import evaluate, visited_errors
from calm_viz import pretrained
from calm_viz.pretrained import checkpoint_path, find_pretrained, load_entry, load_index, pretrained_dir, recipes
from calm_viz.scenarios import PRESET_NAMES, get_scenario

INDEX = load_index()
DEDICATED = [e for e in INDEX if e["kind"] != "conditioned"]
"""The pairs for one setting (the conditioned ones are checked in tests/test_conditioned.py)."""
REQUIRED = {"name", "scenario", "lam", "checkpoint", "metrics"}


def test_index_lists_every_pair_and_the_folder_is_small():
    names = {e["name"] for e in INDEX}
    assert names == {s.name for s in recipes()}
    for name in PRESET_NAMES:
        assert find_pretrained(get_scenario(name), entries=INDEX)["name"] == name
    for family in ("pendulum-2mode", "tracking-4mode"):
        lams = sorted(e["lam"] for e in INDEX if e["name"].startswith(family) and e["kind"] == "calm")
        assert len(lams) >= 8 and lams[0] <= 5 and lams[-1] >= 150
    total = sum(p.stat().st_size for p in pretrained_dir().iterdir())
    assert total < 5 * 2 ** 20


def _first_of_each_system_and_kind(entries) -> set[str]:
    seen = {}
    for e in entries:
        seen.setdefault((e["system"], e["kind"]), e["name"])
    return set(seen.values())


def test_the_folder_is_read_at_use_time_and_entries_resolve_inside_it(tmp_path, monkeypatch):
    """CALM_VIZ_PRETRAINED names another folder (read at each call, not at import); an entry's
    checkpoint is a file name in the folder, and an old-style ``pretrained/NAME`` entry still loads."""
    assert pretrained_dir() == pretrained.SOURCE_DIR  # a source checkout: the top-level folder
    source = checkpoint_path(INDEX[0])
    (tmp_path / "a.safetensors").write_bytes(source.read_bytes())
    (tmp_path / "b.safetensors").write_bytes(source.read_bytes())
    entries = [{**INDEX[0], "name": "new-style", "checkpoint": "a.safetensors"},
               {**INDEX[0], "name": "old-style", "checkpoint": "pretrained/b.safetensors"}]
    (tmp_path / "index.json").write_text(json.dumps(entries))
    monkeypatch.setenv(pretrained.ENV_VAR, str(tmp_path))
    assert pretrained_dir() == tmp_path and [e["name"] for e in load_index()] == ["new-style", "old-style"]
    assert [checkpoint_path(e) for e in load_index()] == [tmp_path / "a.safetensors", tmp_path / "b.safetensors"]
    assert load_entry(pretrained.entry_named("old-style")).meta["pretrained_name"] == "old-style"
    with pytest.raises(ValueError, match="no pretrained pair 'x' in .*; valid: new-style, old-style"):
        pretrained.entry_named("x")
    monkeypatch.delenv(pretrained.ENV_VAR)
    assert pretrained_dir() == pretrained.SOURCE_DIR


def test_updating_the_index_replaces_only_the_named_entries_and_keeps_the_order(tmp_path, monkeypatch):
    """``update_index`` reads the index again and replaces the entries of the same names (the scripts that
    refit or calibrate the shipped pairs), keeping the others and their order."""
    monkeypatch.setenv(pretrained.ENV_VAR, str(tmp_path))
    pretrained.write_index([{"name": "a", "x": 1}, {"name": "b", "x": 2}, {"name": "c", "x": 3}])
    pretrained.update_index([{"name": "c", "x": 30}, {"name": "a", "x": 10}])
    assert load_index() == [{"name": "a", "x": 10}, {"name": "b", "x": 2}, {"name": "c", "x": 30}]


def test_a_conditioned_entry_names_its_checkpoint_inside_the_folder():
    """build_conditioned's entry (conditioned_entry), like build_one's: the file name, resolved in
    :func:`pretrained_dir` wherever the folder is (no ``pretrained/`` prefix)."""
    recipe = pretrained.Recipe("pendulum-2mode-conditioned", "pendulum-2mode", kind="conditioned")
    meta = {"box": pretrained.conditioned_box("pendulum-2mode").to_dict(), "validation_ratio": 0.99,
            "validation_score": 1.0, "at_dedicated": {}, "seed": 0, "status": "finished", "train_seconds": 1.0}
    entry = pretrained.conditioned_entry(recipe, meta)
    assert entry["checkpoint"] == "pendulum-2mode-conditioned.safetensors"
    assert checkpoint_path(entry) == pretrained_dir() / "pendulum-2mode-conditioned.safetensors"


REEVALUATED = _first_of_each_system_and_kind(DEDICATED)
"""Entries whose metrics are re-evaluated by default: the first of each (system, kind); ``-m slow``
re-evaluates every other entry too (the metadata of every entry is checked by default)."""


@pytest.mark.parametrize("entry", DEDICATED, ids=lambda e: e["name"])
def test_entry_matches_its_preset_and_its_recorded_metrics(entry):
    assert REQUIRED <= entry.keys()
    assert checkpoint_path(entry).is_file() and not Path(entry["checkpoint"]).is_absolute()
    preset = get_scenario(entry["scenario"], lam=entry["lam"], weights=entry.get("weights"))
    pair = load_entry(entry)
    assert pair.scenario.matches(preset), entry["name"]
    assert pair.meta["seed"] == entry["seed"] and pair.meta["metrics"] == entry["metrics"]
    assert pair.meta["config"]["budget"] == entry["budget"]


@pytest.mark.parametrize("entry", [e if e["name"] in REEVALUATED else pytest.param(e, marks=pytest.mark.slow)
                                   for e in DEDICATED], ids=lambda e: e["name"])
def test_entry_metrics_hold_on_fresh_episodes(entry):
    """Re-evaluate fresh episodes: the recorded mean must hold within sampling error."""
    preset = get_scenario(entry["scenario"], lam=entry["lam"], weights=entry.get("weights"))
    pair = load_entry(entry)
    rec = entry["metrics"]
    fresh = evaluate(preset, pair.scheduler, pair.estimator, episodes=40, seed=11)
    sd = math.hypot(rec["cost_ci95"], fresh["cost_ci95"]) / 1.96
    assert abs(fresh["cost_mean"] - rec["cost_mean"]) < 4 * sd + 1e-6, (fresh, rec)


@pytest.mark.parametrize("name, unlikely", [("vdp-2mode", 0), ("vdp-2mode-flipped", 1)])
def test_flipping_the_vdp_weights_inverts_the_landscape(name, unlikely):
    s = get_scenario(name)
    pair = load_entry(find_pretrained(s, entries=INDEX))
    _, rec = evaluate(s, pair.scheduler, pair.estimator, episodes=100, seed=0, return_record=True)
    # P(transmit at t+1 | mode of w_t): far higher after the unlikely mode's draws
    sent_next = rec.delta[1:]
    mode = rec.mode[:-1]
    rate_unlikely = sent_next[mode == unlikely].mean().item()
    rate_likely = sent_next[mode != unlikely].mean().item()
    assert rate_unlikely > 2.0 * rate_likely, (rate_unlikely, rate_likely)
    # the visited errors at which it transmits lie on the unlikely mode's side
    v = visited_errors(rec, max_points=10 ** 9)
    toward = s.noise.means[unlikely].numpy()
    sent = v["delta"] > 0.5
    assert (v["e"][sent] @ toward).mean() > 0
    assert (v["e"][~sent] @ toward).mean() < (v["e"][sent] @ toward).mean()


def test_a_dedicated_pair_is_shown_at_its_setting_unless_the_conditioned_pair_is_clearly_better():
    """dedicated_is_better: ties and differences within DEDICATED_MARGIN go to the pair trained for the
    setting; a clear win of the conditioned pair, or nothing recorded, decides as it says."""
    from calm_viz.conditioned import Box
    from calm_viz.pretrained import DEDICATED_MARGIN, dedicated_is_better
    ded = {"name": "d", "metrics": {"cost_mean": 100.0}}

    def cond(J):
        return {"metrics": {"at_dedicated": {"d": J}}}
    assert dedicated_is_better(ded, cond(100.0)) and dedicated_is_better(ded, cond(101.0))
    assert dedicated_is_better(ded, cond(100.0 * (1 - DEDICATED_MARGIN / 2)))  # within the margin: noise
    assert not dedicated_is_better(ded, cond(100.0 * (1 - 2 * DEDICATED_MARGIN)))
    assert dedicated_is_better(ded, {"metrics": {}}) and dedicated_is_better(ded, cond(float("nan")))
    # the shipped index: every dedicated pair inside a conditioned pair's box, and which is shown
    shown = {}
    for entry in (e for e in pretrained.load_index() if e.get("kind") == "conditioned"):
        for e, _ in pretrained.dedicated_in(Box.from_dict(entry["box"]), pretrained.entry_scenario(entry)):
            shown[e["name"]] = dedicated_is_better(e, entry)
    assert shown["pendulum-2mode"] and shown["boeing747-2mode"]  # the presets open on their own pairs
