import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from calm_viz.checkpoint import CheckpointError, load_pair, new_pair, read_meta, save_pair
from calm_viz.cli import main
from calm_viz.metrics import evaluate
from calm_viz.scenarios import get_scenario
from fuzzing import rewrite_checkpoint


@pytest.fixture()
def saved(tmp_path):
    s = get_scenario("pendulum-2mode")
    pair = new_pair(s, hidden=16, e_scale=[2.0, 3.0], x_scale=[1.5, 4.0])
    with torch.no_grad():
        for p in list(pair.scheduler.parameters()) + list(pair.estimator.parameters()):
            p.normal_(0, 0.3, generator=torch.Generator().manual_seed(p.numel()))
    pair.meta = {"config": {"budget": "tiny"}, "seed": 3, "metrics": {"cost_mean": 1.0}}
    path = save_pair(pair, tmp_path / "sub" / "pair.safetensors")
    return s, pair, path


def test_roundtrip_is_exact_and_keeps_metadata(saved):
    s, pair, path = saved
    back = load_pair(path, scenario=s)
    e = torch.randn(50, 2)
    aoi = torch.randint(0, 100, (50,))
    assert torch.equal(back.scheduler.transmit_prob(e), pair.scheduler.transmit_prob(e))
    assert torch.equal(back.estimator(e, aoi), pair.estimator(e, aoi))
    assert back.meta["seed"] == 3 and back.meta["config"]["budget"] == "tiny"
    assert back.meta["versions"]["torch"] == torch.__version__
    assert back.scenario.matches(s)
    doc = read_meta(path)
    assert doc["scenario"]["noise"]["weights"] == [0.3, 0.7] and doc["scenario"]["lam"] == 45.0


def test_missing_corrupt_and_mismatched_files_say_what_is_wrong(saved, tmp_path):
    s, _, path = saved
    with pytest.raises(CheckpointError, match="does not exist"):
        load_pair(tmp_path / "nope.safetensors")
    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_pair(bad)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CheckpointError):
        load_pair(truncated)
    with pytest.raises(CheckpointError, match="is for a 2-D system .* but scenario 'boeing747-2mode' is 4-D"):
        load_pair(path, scenario=get_scenario("boeing747-2mode"))
    with pytest.raises(CheckpointError, match="trained on system 'pendulum', not 'tracking'"):
        load_pair(path, scenario=get_scenario("tracking-4mode-lam15"))


def test_loading_never_unpickles(saved, tmp_path, monkeypatch):
    """The loader works with pickle and torch.load disabled, and a pickle file is refused, not run."""
    import pickle
    _, pair, path = saved

    def forbidden(*a, **k):
        raise AssertionError("the loader unpickled something")
    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    back = load_pair(path)
    assert torch.equal(back.scheduler.net[0].weight, pair.scheduler.net[0].weight)
    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(b"\x80\x04\x95" + b"cos\nsystem\n(S'echo pwned'\ntR." * 3)
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_pair(evil)


def test_checksum_catches_flipped_weight_bytes(saved, tmp_path):
    _, _, path = saved
    data = bytearray(path.read_bytes())
    header = 8 + int.from_bytes(data[:8], "little")
    for k, offset in enumerate((0, 17, 101, len(data) - header - 3)):
        bad = bytearray(data)
        bad[header + offset] ^= 0x10
        p = tmp_path / f"flipped{k}.safetensors"
        p.write_bytes(bytes(bad))
        with pytest.raises(CheckpointError, match="checksum|NaN"):
            load_pair(p)


def _with_meta(path, tmp_path, edit):
    """A copy of the checkpoint at ``path`` with its metadata document changed by ``edit``."""
    from safetensors.torch import load_file, save_file
    doc = read_meta(path)
    edit(doc)
    out = tmp_path / "edited.safetensors"
    save_file(load_file(str(path)), str(out), metadata={"calm_viz": json.dumps(doc)})
    return out


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["networks"]["scheduler"].update(hidden=-4), "networks.scheduler.hidden must be an integer in 1..4096"),
    (lambda d: d["networks"]["estimator"].update(layers=200_000), "networks.estimator.layers must be an integer in 1..16"),
    (lambda d: d["networks"]["scheduler"].update(hidden=1e9), "networks.scheduler.hidden"),
    (lambda d: d["networks"].update(dim=3), "networks.dim 3 does not match"),
    (lambda d: d.pop("networks"), "'networks' must be an object"),
    (lambda d: d.update(scenario=[1, 2]), "'scenario' must be an object"),
    (lambda d: d["scenario"].pop("noise"), "invalid scenario record"),
    (lambda d: d["networks"]["estimator"].update(inputs="everything"), "networks.estimator.inputs"),
    (lambda d: d.update(checksum="0" * 64), "fails its checksum"),
])
def test_metadata_is_validated_before_anything_is_built(saved, tmp_path, edit, message):
    _, _, path = saved
    with pytest.raises(CheckpointError, match=message):
        load_pair(_with_meta(path, tmp_path, edit))


def test_odd_paths_are_named_and_saves_do_not_collide(saved, tmp_path):
    import os
    import threading
    s, pair, path = saved
    link = tmp_path / "link.safetensors"
    link.symlink_to(tmp_path / "missing.safetensors")
    with pytest.raises(CheckpointError, match="is a symbolic link"):
        save_pair(pair, link)
    fifo = tmp_path / "fifo.safetensors"
    os.mkfifo(fifo)
    with pytest.raises(CheckpointError, match="is a FIFO"):
        load_pair(fifo)
    with pytest.raises(CheckpointError, match="exists; pass --force"):
        save_pair(pair, path, overwrite=False)
    target = tmp_path / "shared.safetensors"
    errors = []

    def writer():
        try:
            for _ in range(10):
                save_pair(pair, target)
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)
    threads = [threading.Thread(target=writer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert load_pair(target).scenario.matches(s)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_cli_mixes_a_learned_half_with_a_baseline_half(saved, capsys):
    s, pair, path = saved
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", f"checkpoint:{path}",
                 "--estimator", "linear", "--episodes", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    from calm_viz.policies import LinearEstimator
    ref = evaluate(s, pair.scheduler, LinearEstimator(s.system, s.noise), episodes=10, seed=0)
    assert out["cost_mean"] == pytest.approx(ref["cost_mean"], rel=1e-9)
    assert main(["evaluate", "--scenario", "boeing747-2mode", "--scheduler", "always",
                 "--estimator", f"checkpoint:{path}", "--episodes", "10"]) == 2
    assert "is for a 2-D system" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "nope", "--out", "X"], "unknown scenario"),
    (["--scenario", "vdp-2mode", "--weights", "1", "2", "3", "--out", "X"], "has 2 modes, got 3"),
    (["--scenario", "vdp-2mode", "--lam", "-2", "--out", "X"], "--lam must be"),
    (["--scenario", "vdp-2mode", "--out", "/proc/forbidden/pair.safetensors"], "not writable"),
    (["--scenario", "vdp-2mode", "--out", "X", "--horizon", "0"], "--horizon must be an integer in 1..10000, got 0"),
    (["--scenario", "vdp-2mode", "--out", "X", "--val-horizon", "100"], "TrainConfig.val_horizon must be >= 4 x horizon"),
    (["--scenario", "vdp-2mode", "--out", "X", "--init", "/nonexistent.safetensors"], "does not exist"),
])
def test_train_rejects_bad_input_before_training(argv, message, tmp_path, capsys):
    argv = [a.replace("X", str(tmp_path / "out.safetensors")) for a in argv]
    with pytest.raises(SystemExit) if {"--lam", "--horizon"} & set(argv) else _nothing():  # flag errors: argparse
        rc = main(["train", *argv, "--quiet"])
        assert rc != 0
    err = capsys.readouterr().err
    assert message in err
    assert "J=" not in err  # no training progress was made
    assert not (tmp_path / "out.safetensors").exists()


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_train_cli_writes_a_checkpoint_with_metrics(tmp_path):
    out = tmp_path / "p.safetensors"
    assert main(["train", "--scenario", "vdp-2mode", "--budget", "tiny", "--out", str(out), "--quiet",
                 "--eval-episodes", "20", "--seed", "4", "--starts", "paper", "--pretrain-iters", "2",
                 "--n-envs", "16", "--val-episodes", "16", "--horizon", "20", "--val-horizon", "80", "--hidden", "8"]) == 0
    doc = read_meta(out)
    assert doc["seed"] == 4 and doc["config"]["budget"] == "tiny" and doc["metrics"]["episodes"] == 20
    assert doc["config"]["n_envs"] == 16 and doc["config"]["val_horizon"] == 80  # the flags reach the run
    assert doc["scenario"]["system"] == "vdp" and doc["scenario"]["lam"] == 0.7


def test_a_foreign_step_function_runs_only_when_trusted(tmp_path, monkeypatch):
    """A checkpoint naming a step that is not a trusted step function is refused (loading would run the
    file author's code), unless the user gives the scenario that defines it, or trusts that function."""
    import sys as _sys
    (tmp_path / "mydyn.py").write_text("def step(x, w, a=0.5):\n    return a * x + w\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from calm_viz.scenarios import scenario_from_doc
    with pytest.warns(UserWarning, match="runs code: its system imports 'mydyn' and calls 'mydyn:step'"):
        s = scenario_from_doc({"name": "mine", "lam": 2.0, "system": {"kind": "nonlinear", "dim": 1,
                                                                      "function": "mydyn:step", "args": {"a": 0.8}},
                               "noise": {"weights": [1.0], "means": [[0.0]], "covs": [[[1.0]]]}})
    path = save_pair(new_pair(s, hidden=8, layers=1), tmp_path / "mine.safetensors")
    _sys.modules.pop("mydyn", None)
    with pytest.raises(CheckpointError, match="'mydyn:step' is not a trusted step function: loading it would import"):
        load_pair(path)
    assert "mydyn" not in _sys.modules  # refused before importing anything
    assert load_pair(path, scenario=s).scenario.system is s.system
    monkeypatch.setenv("CALM_VIZ_TRUSTED_STEPS", "mydyn:step")
    back = load_pair(path)
    assert back.scenario.system.step(torch.ones(1, 1), torch.zeros(1, 1)).item() == pytest.approx(0.8)


@pytest.mark.parametrize("function", ["calm_viz.tasks:run_tasks", "calm_viz.sweep:run_sweep", "builtins:print",
                                      "os:system"])
def test_a_checkpoint_may_name_only_registered_step_functions(saved, tmp_path, monkeypatch, function):
    """Issue 21: "trusted" meant all of calm_viz (511 callables; ``calm_viz.sweep:run_tasks`` created
    directories and a lock file where the file said). Fails if trust is a package prefix again (mutant:
    ``check_trusted`` accepting any ``calm_viz.`` module) or if the function is called at all."""
    import calm_viz.steps as steps
    _, _, path = saved
    calls = []
    monkeypatch.setattr(steps, "load_step", lambda *a, **k: calls.append(a) or (_ for _ in ()).throw(AssertionError))

    def evil(d):
        d["scenario"]["system"] = "evil"
        d["scenario"]["system_spec"] = {"kind": "nonlinear", "name": "evil", "dim": 2, "function": function, "args": {}}
    with pytest.raises(CheckpointError, match=f"{function!r} is not a trusted step function"):
        load_pair(rewrite_checkpoint(path, tmp_path / "evil.safetensors", edit=evil))
    assert not calls


def test_a_format_2_checkpoint_without_its_checksum_is_refused(saved, tmp_path):
    """Fails if format 2 is accepted without a checksum (mutant: the ``checksum`` check in
    ``validate_meta`` removed), so weights could be changed by dropping the field; a format-1 file
    (written before checksums) still loads."""
    s, pair, path = saved
    with pytest.raises(CheckpointError, match="'checksum' is missing"):
        load_pair(_with_meta(path, tmp_path, lambda d: d.pop("checksum")))
    legacy = load_pair(_with_meta(path, tmp_path, lambda d: (d.pop("checksum"), d.update(format=1))))
    e = torch.randn(8, 2)
    assert torch.equal(legacy.scheduler.transmit_prob(e), pair.scheduler.transmit_prob(e))


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_a_forged_checkpoint_with_non_finite_weights_is_refused_in_one_line(saved, tmp_path, value):
    from safetensors.torch import load_file
    _, _, path = saved
    for name in ("scheduler.net.0.weight", "estimator.age_offset", "estimator.x_seen"):
        t = load_file(str(path))[name].clone()
        t.view(-1)[1] = value
        bad = rewrite_checkpoint(path, tmp_path / "forged.safetensors", tensors={name: t})
        with pytest.raises(CheckpointError) as exc:
            load_pair(bad)
        assert f"tensor {name} contains NaN or inf" in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("field, literal", [("metrics.cost_mean", "NaN"), ("seed", "Infinity"),
                                            ("scenario.lam", "-Infinity"), ("scenario.noise.means[1][0]", "1e400"),
                                            ("networks.dim", "NaN")])
def test_non_finite_metadata_values_are_refused_in_one_line(saved, tmp_path, field, literal):
    """json.loads reads NaN, Infinity and 1e400 as floats that are not finite: anywhere in the document,
    a free-form field (metrics) as much as a field the loader reads, they are refused by name."""
    _, _, path = saved
    doc = read_meta(path)
    *parents, last = field.replace("[", ".").replace("]", "").split(".")
    node = doc
    for key in parents:
        node = node[int(key)] if key.isdigit() else node[key]
    node[int(last) if last.isdigit() else last] = "@@"
    bad = rewrite_checkpoint(path, tmp_path / "forged.safetensors", meta_text=json.dumps(doc).replace('"@@"', literal))
    for load in (load_pair, read_meta):
        with pytest.raises(CheckpointError) as exc:
            load(bad)
        assert f"metadata field {field} is" in str(exc.value) and "finite numbers only" in str(exc.value)
        assert "\n" not in str(exc.value)
    assert load_pair(rewrite_checkpoint(path, tmp_path / "fine.safetensors")).meta["seed"] == 3  # the rewrite alone loads


def test_a_conditioned_checkpoint_with_non_finite_weights_is_refused(tmp_path):
    from safetensors.torch import load_file
    from calm_viz.conditioned import Box, ConditionedPair, save_conditioned
    from calm_viz.baselines import start_offsets
    s = get_scenario("pendulum-2mode")
    pair = ConditionedPair(s, Box.full((0.5, 50.0), 2), start_offsets(s)[0], hidden=8, layers=1, head_hidden=8)
    path = save_conditioned(pair, tmp_path / "c.safetensors")
    name = sorted(load_file(str(path)))[0]
    t = load_file(str(path))[name].clone()
    t.view(-1)[0] = float("nan")
    with pytest.raises(CheckpointError, match=f"tensor {name} contains NaN or inf"):
        load_pair(rewrite_checkpoint(path, tmp_path / "forged.safetensors", tensors={name: t}))
    assert load_pair(rewrite_checkpoint(path, tmp_path / "fine.safetensors")).scenario.matches(s)


@pytest.mark.parametrize("edit", [
    lambda d: d["scenario"].update(lam=1.0),
    lambda d: d["scenario"]["noise"]["means"][0].__setitem__(0, 9.0),
    lambda d: d["scenario"]["system_spec"]["A"][0].__setitem__(0, 1.1),
    lambda d: d.update(metrics={"cost_mean": 0.5}),
], ids=["lam", "means", "A", "metrics"])
def test_the_checksum_covers_the_metadata(saved, tmp_path, edit):
    """Issue 21: an edited lambda, mean or A loaded (J on the pair's own scenario 753.9 -> 1341.9).
    Fails if the format-3 checksum leaves the metadata out (mutant: ``checksum(tensors, None)`` in
    ``write_checkpoint`` and ``read_tensors``)."""
    _, _, path = saved
    assert read_meta(path)["format"] == 3
    with pytest.raises(CheckpointError, match="fails its checksum: the weights or metadata were changed"):
        load_pair(_with_meta(path, tmp_path, edit))


def test_format_2_files_load_as_before(saved, tmp_path):
    """A format-2 file (the shipped pairs) checksums its tensors alone: it loads, an edit of its
    metadata loads as it always did, a changed weight is still refused."""
    from calm_viz.pretrained import checkpoint_path, load_index
    s, pair, path = saved
    old = rewrite_checkpoint(path, tmp_path / "old.safetensors", fmt=2)
    assert read_meta(old)["format"] == 2
    back = load_pair(old)
    e = torch.randn(8, 2)
    assert torch.equal(back.scheduler.transmit_prob(e), pair.scheduler.transmit_prob(e))
    assert load_pair(_with_meta(old, tmp_path, lambda d: d["scenario"].update(lam=1.0))).scenario.lam == 1.0
    from safetensors.torch import load_file, save_file
    tampered = tmp_path / "tampered.safetensors"
    t = load_file(str(old))
    save_file({**t, "scheduler.quad": t["scheduler.quad"] + 1}, str(tampered), metadata={"calm_viz": json.dumps(read_meta(old))})
    with pytest.raises(CheckpointError, match="fails its checksum: the weights were changed"):
        load_pair(tampered)
    shipped = checkpoint_path(load_index()[0])
    assert read_meta(shipped)["format"] == 2
    assert load_pair(shipped).scenario.name == load_index()[0]["scenario"]


@pytest.mark.parametrize("value", [True, 3.0, "3", None])
def test_format_must_be_an_integer(saved, tmp_path, value):
    """Issue 21: ``"format": true`` skipped the checksum (True == 1). Fails if the format is compared
    by value (mutant: ``doc.get("format") not in READ_FORMATS``)."""
    _, _, path = saved
    with pytest.raises(CheckpointError, match="'format' must be one of the integers 1, 2, 3"):
        load_pair(_with_meta(path, tmp_path, lambda d: d.update(format=value)))


def test_a_zero_d_tensor_is_named_not_a_traceback(saved, tmp_path):
    """Issue 21: a checkpoint with a 0-d tensor raised RuntimeError in ``checksum()``."""
    _, _, path = saved
    out = rewrite_checkpoint(path, tmp_path / "scalar.safetensors", tensors={"scheduler.extra": torch.tensor(1.5)})
    with pytest.raises(CheckpointError, match=r"scheduler.extra has shape \(\), expected no such tensor"):
        load_pair(out)


def test_declared_sizes_are_allocated_only_once_the_tensors_fit(saved, tmp_path, monkeypatch):
    """Issue 21: a 41 kB file declaring 4096 x 16 networks allocated 2.2 GB for 26 s before the shape
    check refused it. Fails if a declared network is built on a real device before its tensors'
    shapes are checked (mutant: the meta-device skeleton in ``load_part`` removed)."""
    _, _, path = saved
    built = []
    init = torch.nn.Linear.__init__

    def spy(self, *args, **kwargs):
        init(self, *args, **kwargs)
        built.append((self.weight.numel(), self.weight.device.type))
    monkeypatch.setattr(torch.nn.Linear, "__init__", spy)

    def huge(d):
        d["networks"]["scheduler"].update(hidden=4096, layers=16)
        d["networks"]["estimator"].update(hidden=4096, layers=16)
    out = rewrite_checkpoint(path, tmp_path / "huge.safetensors", edit=huge)
    with pytest.raises(CheckpointError, match=r"lacks scheduler.net|scheduler.net.* has shape"):
        load_pair(out)
    assert built and all(device == "meta" or n < 1 << 20 for n, device in built)


def test_loading_a_pair_does_not_import_torchs_compiler():
    """A checkpoint's skeleton is built on the meta device, where ``one_hot`` (the age features) runs through
    torch's Python decompositions, whose first use imports ``torch._dynamo``: 2.5 s of the first load in a
    process (the dashboard's first paint, every ``calm-viz evaluate checkpoint:...``). Fails if the age
    features are computed on the module's device again (mutant: ``aoi_features(torch.arange(AOI_CAP + 1))``
    in ``ConditionedPair.__init__`` or ``ResidualEstimator.__init__``)."""
    code = ("import sys\n"
            "from calm_viz.checkpoint import load_conditioned, load_pair\n"
            "load_conditioned('pretrained/pendulum-3mode-conditioned.safetensors')\n"
            "load_pair('pretrained/pendulum-2mode.safetensors')\n"
            "print(sorted(m for m in sys.modules if m.startswith('torch._dynamo')))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
