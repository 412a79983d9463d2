"""One identity for a scenario (:meth:`Scenario.key`), and every cache keyed by it: the dashboard's
rollouts, the offset + threshold fit, the pretrained matching."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from calm_viz import baselines, metrics, pretrained
from calm_viz.app.evaluation import Evaluator
from calm_viz.policies import LinearEstimator, NeverScheduler
from calm_viz.scenarios import get_scenario, load_scenario_file

PENDULUM = {"lam": 45.0, "system": "pendulum",
            "noise": {"weights": [0.3, 0.7], "means": [[-3, -3], [3, 3]], "covs": [[[0.5, 0], [0, 0.5]]] * 2}}


def scenario_file(tmp_path, name: str, **changes):
    """A scenario file on the built-in pendulum: PENDULUM with ``changes`` (noise fields merged)."""
    doc = {**PENDULUM, "name": name, **{k: v for k, v in changes.items() if k != "noise"}}
    doc["noise"] = {**PENDULUM["noise"], **changes.get("noise", {})}
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(doc))
    return load_scenario_file(path)


@pytest.fixture
def files(tmp_path):
    """Four files on the pendulum with the same weights: ``a``; ``renamed`` (a's content under another
    name and description); ``other_means``; ``other_lam``."""
    return {"a": scenario_file(tmp_path, "a"),
            "renamed": scenario_file(tmp_path, "renamed", description="the same as a"),
            "other_means": scenario_file(tmp_path, "other-means", noise={"means": [[-1, -1], [1, 1]]}),
            "other_lam": scenario_file(tmp_path, "other-lam", lam=5.0)}


def test_the_key_is_the_system_and_the_noise_not_the_name(files):
    a, renamed, means, lam = files["a"], files["renamed"], files["other_means"], files["other_lam"]
    assert a.key() == renamed.key() and a.key(lam=True) == renamed.key(lam=True) and a.matches(renamed)
    assert a.key() != means.key() and not a.matches(means)
    assert a.key() == lam.key() and a.key(lam=True) != lam.key(lam=True)
    assert not a.matches(lam) and a.matches(lam, lam=False)
    assert a.key() == get_scenario("pendulum-2mode").key()  # the preset is this scenario
    assert a.key() != get_scenario("pendulum-2mode", weights=[0.31, 0.69]).key()
    assert a.key() != get_scenario("pendulum-3mode").key() and a.key() != get_scenario("vdp-2mode").key()
    doc = json.loads(a.key(lam=True))
    assert doc["system"]["name"] == "pendulum" and doc["noise"]["means"] == [[-3.0, -3.0], [3.0, 3.0]]
    assert doc["lam"] == 45.0 and sorted(doc) == ["lam", "noise", "system"]  # no scenario name or description
    # a slider's rebalancing leaves float noise: 0.69 and 0.6899999999999999 are one scenario
    assert a.with_weights([0.31, 0.69]).key() == a.with_weights([0.31, 0.6899999999999999]).key()


def test_the_key_is_the_same_in_another_process(files, tmp_path):
    probe = ("import sys; from calm_viz.scenarios import get_scenario, load_scenario_file; "
             "print(get_scenario('vdp-2mode').key(lam=True)); print(load_scenario_file(sys.argv[1]).key(lam=True))")
    out = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "other-means.json")], capture_output=True,
                         text=True, check=True).stdout.splitlines()
    assert out == [get_scenario("vdp-2mode").key(lam=True), files["other_means"].key(lam=True)]


def test_two_scenario_files_never_get_each_others_cached_baselines(files):
    """The dashboard's rollout cache: the never + linear J of each file is its own. Fails with the
    old key (system name, weights and seed: a file with other means got the first file's rollouts)."""
    ev = Evaluator()
    taus = np.asarray([1.0, 10.0], dtype=np.float32)
    for name in ("a", "other_means", "renamed"):
        s = files[name]
        got = ev.baselines(s, taus, 0, 8).singles["never + linear"].summary(s.lam)["cost_mean"]
        ref = metrics.evaluate(s, NeverScheduler(), LinearEstimator(s.system, s.noise), episodes=8, seed=0)
        assert got == pytest.approx(ref["cost_mean"], rel=1e-9), name
    assert ev.cache.misses == 2 and ev.cache.hits == 1  # the renamed file is the first one again


def test_the_offset_fit_is_cached_by_the_key_with_lambda(files, monkeypatch):
    """Fails if the fit's cache key leaves out the means (or lambda, which sets the fit's taus)."""
    fits = []
    monkeypatch.setattr(baselines, "fit", lambda s, **kw: fits.append(s.name) or object())
    monkeypatch.setattr(baselines, "_FITS", baselines.ScenarioCache(baselines.FIT_CACHE_BYTES, max_items=32, lam=True))
    a = baselines.fitted_for(files["a"])
    assert baselines.fitted_for(files["renamed"]) is a
    assert baselines.fitted_for(files["other_means"]) is not a
    assert baselines.fitted_for(files["other_lam"]) is not a
    assert baselines.fitted_for(files["a"], seed=1) is not a
    assert fits == ["a", "other-means", "other-lam", "a"]


def test_pretrained_matching_uses_the_key(files):
    entries = [{"name": name, "kind": "calm", "checkpoint": f"{name}.safetensors", "lam": s.lam,
                "scenario_record": s.to_dict()} for name, s in files.items() if name != "renamed"]
    find = lambda s: (pretrained.find_pretrained(s, entries=entries) or {}).get("name")  # noqa: E731
    assert find(files["renamed"]) == "a" and find(files["other_means"]) == "other_means"
    assert find(files["a"].with_lam(7.0)) is None
    assert [e["name"] for e in pretrained.lambda_family(files["renamed"], entries=entries)] == ["other_lam", "a"]


def test_a_presets_overrides_are_part_of_its_identity():
    """``get_scenario`` with ``lam``, ``weights`` or ``system`` gives that scenario (fails if an override
    is ignored: the lambda override once was, in a mutant no other test caught)."""
    base = get_scenario("vdp-2mode")
    lam = get_scenario("vdp-2mode", lam=5.0)
    assert lam.lam == 5.0 and base.lam == 0.7 and lam.key() == base.key() and lam.key(lam=True) != base.key(lam=True)
    flipped = get_scenario("vdp-2mode", weights=[0.7, 0.3])
    assert flipped.noise.weights.tolist() == [0.7, 0.3] and flipped.matches(get_scenario("vdp-2mode-flipped"))
    literal = get_scenario("vdp-2mode", system="vdp-literal")
    assert literal.system_name == "vdp-literal" and literal.key() != base.key()
