import json
import subprocess
import sys

import pytest
import torch

from calm_viz.checkpoint import CheckpointError, load_pair, new_pair, read_meta, save_pair
from calm_viz.cli import main
from calm_viz.metrics import evaluate
from calm_viz.scenarios import get_scenario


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


def test_loading_never_unpickles(saved):
    _, _, path = saved
    assert path.read_bytes()[8:9] == b"{"  # a safetensors JSON header, no pickle stream
    assert b"\x80\x04" not in path.read_bytes()[:200]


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
    (["--scenario", "vdp-2mode", "--out", "X", "--horizon", "0"], "TrainConfig.horizon"),
    (["--scenario", "vdp-2mode", "--out", "X", "--init", "/nonexistent.safetensors"], "does not exist"),
])
def test_train_rejects_bad_input_before_training(argv, message, tmp_path):
    argv = [a.replace("X", str(tmp_path / "out.safetensors")) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "calm_viz.cli", "train", *argv, "--quiet"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert "J=" not in proc.stderr  # no training progress was made
    assert not (tmp_path / "out.safetensors").exists()


def test_train_cli_writes_a_checkpoint_with_metrics(tmp_path):
    out = tmp_path / "p.safetensors"
    proc = subprocess.run([sys.executable, "-m", "calm_viz.cli", "train", "--scenario", "vdp-2mode", "--budget", "tiny",
                           "--out", str(out), "--quiet", "--eval-episodes", "20", "--seed", "4"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = read_meta(out)
    assert doc["seed"] == 4 and doc["config"]["budget"] == "tiny" and doc["metrics"]["episodes"] == 20
    assert doc["scenario"]["system"] == "vdp" and doc["scenario"]["lam"] == 0.7
