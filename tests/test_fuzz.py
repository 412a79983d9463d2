"""Generated input against the CLI, the mixture and scenario constructors and checkpoint loading.

Every case must end in a success with finite numbers or a one-line error: no traceback, no hang
(a per-case time limit), no silent NaN. The default run takes a seeded sample of each generator;
``-m slow`` runs at least 1,000 cases of each. Cases are generated from ``random.Random(seed)``, so a
failure names its case number and can be replayed.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import random
import signal
import time
import traceback

import pytest
import torch

from calm_viz.checkpoint import CheckpointError, load_pair, new_pair, save_pair
from calm_viz.cli import main
from calm_viz.noise import COV_MAX, MAX_DIM, MAX_MODES, MEAN_MAX, GaussianMixture, diag
from calm_viz.scenarios import PRESET_NAMES, Scenario, get_scenario
from fuzzing import CASE_LIMIT_S, Hang, one_line, time_limit

SAMPLE = {"cli": 16, "mixture": 300, "scenario": 120, "checkpoint": 45}
"""Cases per generator in the default run (a few seconds in all)."""
FULL = 1000
"""Cases per generator with ``-m slow``."""


class Failures:
    """Collects failing cases; the assertion message shows the first few."""

    def __init__(self, name: str):
        self.name, self.items, self.count = name, [], 0

    def add(self, case, why: str) -> None:
        self.count += 1
        if len(self.items) < 8:
            self.items.append(f"case {case!r}:\n    {why}")

    def check(self, total: int) -> None:
        assert not self.items, (f"{self.count} of {total} {self.name} cases failed:\n" + "\n".join(self.items))


def finite_tree(value) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(finite_tree(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(finite_tree(v) for v in value)
    return True


# ------------------------------------------------------------------------------------------------ CLI
def run_cli(argv: list[str], limit: float = CASE_LIMIT_S) -> tuple[int | None, str, str, str | None]:
    """``main(argv)`` in-process: (exit status, stdout, stderr, traceback or None)."""
    out, err = io.StringIO(), io.StringIO()
    tb = None
    code = None
    try:
        with time_limit(limit), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    except Hang as exc:
        tb = f"HANG: {exc}"
    except BaseException:  # noqa: BLE001 - a traceback is what we look for
        tb = traceback.format_exc(limit=-4)
    return code, out.getvalue(), err.getvalue(), tb


def judge_cli(argv, code, out, err, tb) -> str | None:
    """None if the outcome is acceptable, else why not."""
    if tb is not None:
        return tb.strip().splitlines()[-1] + " <- " + " | ".join(tb.strip().splitlines()[-4:-1])
    if "Traceback" in err or "Traceback" in out:
        return "a traceback was printed: " + err.strip()[-300:]
    if code == 0:
        if "--json" in argv:
            try:
                doc = json.loads(out, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
            except ValueError as exc:
                return f"--json printed invalid JSON ({exc}): {out[:200]!r}"
            if not finite_tree(doc):
                return f"exit 0 with a non-finite number: {out[:300]!r}"
            if isinstance(doc, dict) and doc.get("cost_mean") is None and argv[:1] == ["evaluate"]:
                return f"exit 0 without a cost: {out[:300]!r}"
        else:
            words = out.replace(",", " ").replace("(", " ").replace(")", " ").lower().split()
            if any(w in ("nan", "inf", "-inf", "+inf") for w in words):
                return f"exit 0 printed a non-finite number: {out[:300]!r}"
        return None
    errors = [line for line in err.splitlines() if "error:" in line]
    if len(errors) != 1:
        return f"exit {code} without exactly one error line: {err.strip()[-400:]!r}"
    if len(errors[0]) > 1500:
        return f"an error line of {len(errors[0])} characters"
    return None


NUMBERS = ["0", "1", "-1", "2", "3", "8", "1.5", "nan", "inf", "-inf", "1e400", "1e39", "1e13", "1e12", "2**64",
           str(2 ** 64), str(2 ** 63), str(2 ** 32), str(2 ** 32 - 1), "9" * 400, "", " ", "true", "0x10", "1_000",
           "-0", "1e-300", "٣", "10"]


def _num(rng: random.Random, small: list[str]) -> str:
    return rng.choice(small) if rng.random() < 0.9 else rng.choice(NUMBERS)


def _noise_json(rng: random.Random, dim: int) -> str:
    kind = rng.randrange(12)
    k = rng.choice([1, 2, 3])
    w = [1.0 / k] * k
    means = [[rng.uniform(-5, 5) for _ in range(dim)] for _ in range(k)]
    covs = [diag(*[rng.uniform(0.1, 2.0) for _ in range(dim)]) for _ in range(k)]
    doc = {"weights": w, "means": means, "covs": covs}
    if kind == 0:
        return "[" * rng.choice([10, 100, 5000]) + "]" * rng.choice([0, 10, 5000])
    if kind == 1:
        return '{"weights": [' + "9" * rng.choice([400, 5000]) + '], "means": [[0]], "covs": [[[1]]]}'
    if kind == 2:
        doc["covs"][0][0][0] = rng.choice([1e30, 1e300, -1.0, 0.0])
    elif kind == 3:
        doc["means"][0][0] = rng.choice([1e39, 1e300, 1e9])
    elif kind == 4:
        doc["weights"] = [True] * k
    elif kind == 5:
        return json.dumps(doc).replace(str(w[0]), "NaN", 1)
    elif kind == 6:
        doc.pop(rng.choice(["weights", "means", "covs"]))
    elif kind == 7:
        doc["weights"] = [1.0 / 20000] * 20000
    elif kind == 8:
        return rng.choice(["null", "1", '"x"', "{", "", "{}", "[]", '{"weights": "ab"}'])
    elif kind == 9 and dim >= 2:
        doc["covs"][0][0][1] = 0.3
    return json.dumps(doc)


def gen_cli(rng: random.Random, paths: dict) -> list[str]:
    """One generated ``calm-viz`` argv (never a command that would serve or train for long)."""
    r = rng.random()
    if r < 0.06:
        return ["scenarios"] + (["--json"] if rng.random() < 0.5 else [])
    if r < 0.14:  # serve: always with an input that must be refused, so nothing ever binds
        bad = rng.choice([["--host", "999.1.1.1"], ["--host", "bogus.invalid"], ["--host", "0.0.0.0"],
                          ["--host", ""], ["--host", "192.0.2.1"], ["--host", "a b"], ["--port", rng.choice(["-1", "65536", "99999", "1.5", "x", "", "1e3", str(2 ** 64)])],
                          ["--scenario", "nope"], ["--allow-origin", rng.choice(["evil", "ftp://x", "http://x/p"])]])
        return ["serve", *bad, "--port", "0"] if bad[0] != "--port" else ["serve", *bad]
    if r < 0.24:  # train: always with one refused input, so it fails before training
        argv = ["train", "--scenario", rng.choice(PRESET_NAMES), "--out", paths["out"], "--budget", "tiny", "--quiet"]
        bad = rng.choice([["--lam", rng.choice(["-1", "nan", "inf", "1e13", "x"])], ["--seed", rng.choice(["-1", str(2 ** 64), "x"])],
                          ["--eval-episodes", rng.choice(["0", "1e8", str(2 ** 63)])], ["--init", paths["corrupt"]],
                          ["--weights", "0.5"], ["--noise", _noise_json(rng, 9)], ["--scenario", "nope"],
                          ["--out", paths["dir"]], ["--budget", "huge"], ["--threads", "0"]])
        return argv + bad
    dim_of = {n: get_scenario(n).system.dim for n in PRESET_NAMES}
    name = rng.choice(PRESET_NAMES) if rng.random() < 0.95 else rng.choice(["nope", "", "../../etc/passwd", "PENDULUM-2MODE"])
    dim = dim_of.get(name, 2)
    sched = rng.choice(["always", "never", f"periodic:{_num(rng, ['1', '3', '10'])}", f"threshold:{_num(rng, ['0', '2', '20'])}",
                        f"checkpoint:{paths['good']}"] * 3 + [f"checkpoint:{paths['corrupt']}", "checkpoint:/nonexistent",
                                                             "periodic", "threshold:", "bogus", ""])  # (threshold:fit, offset:fit: seconds each)
    est = rng.choice(["linear", "zero-mean", f"checkpoint:{paths['good']}"] * 3 + [f"checkpoint:{paths['corrupt']}",
                                                                               "checkpoint:", "nope"])
    argv = ["evaluate", "--scenario", name, "--scheduler", sched, "--estimator", est,
            "--episodes", _num(rng, ["1", "2", "4"]), "--horizon", _num(rng, ["1", "5", "20", "40"])]
    if rng.random() < 0.5:
        argv += ["--seed", _num(rng, ["0", "1", "7", str(2 ** 32 - 1)])]
    if rng.random() < 0.3:
        argv += ["--lam", _num(rng, ["0", "1", "45", "1e12"])]
    if rng.random() < 0.1:
        argv += ["--weights", *[_num(rng, ["0.5", "1", "0", "0.2"]) for _ in range(rng.choice([1, 2, 3, 4]))]]
    if rng.random() < 0.1:
        argv += ["--system", rng.choice(["vdp", "vdp-literal", "pendulum", "nope", ""])]
    if rng.random() < 0.1:
        argv += ["--noise", _noise_json(rng, dim)]
    if rng.random() < 0.2:
        argv += ["--sample"]
    if rng.random() < 0.6:
        argv += ["--json"]
    if rng.random() < 0.03:
        argv += [rng.choice(["--bogus", "extra", "--episodes"])]
    return argv


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    good = d / "good.safetensors"
    save_pair(new_pair(get_scenario("pendulum-2mode"), hidden=8, layers=1), good)
    corrupt = d / "corrupt.safetensors"
    data = bytearray(good.read_bytes())
    data[len(data) // 2] ^= 0xFF
    corrupt.write_bytes(bytes(data))
    return {"good": str(good), "corrupt": str(corrupt), "out": str(d / "out.safetensors"), "dir": str(d), "root": d}


@pytest.mark.parametrize("n", [SAMPLE["cli"], pytest.param(FULL, marks=pytest.mark.slow)])
def test_cli_fuzz(n, files):
    rng = random.Random(11)
    fails = Failures("CLI")
    outcomes = {"ok": 0, "error": 0}
    for i in range(n):
        argv = gen_cli(rng, files)
        code, out, err, tb = run_cli(argv)
        why = judge_cli(argv, code, out, err, tb)
        if why:
            fails.add((i, argv if len(str(argv)) < 400 else str(argv)[:400]), why)
        else:
            outcomes["ok" if code == 0 else "error"] += 1
        assert not os.path.exists(files["out"]), f"case {i} trained: {argv}"
    fails.check(n)
    assert outcomes["ok"] > n // 10 and outcomes["error"] > n // 10, outcomes  # both outcomes are exercised


# ----------------------------------------------------------------------------------- the CLI, targeted
def test_cli_numeric_bounds_and_messages():
    base = ["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "linear"]
    for flag, value, text in (("--seed", str(2 ** 64), "--seed must be an integer in 0..4294967295"),
                              ("--seed", "-1", "--seed must be an integer in 0..4294967295"),
                              ("--episodes", str(2 ** 63), "--episodes must be an integer in 1..10000"),
                              ("--episodes", "1e8", "--episodes must be an integer in 1..10000"),
                              ("--horizon", "99999999", "--horizon must be an integer in 1..10000"),
                              ("--lam", "1e39", "--lam must be a finite number in 0..1e+12"),
                              ("--lam", "nan", "--lam must be a finite number in 0..1e+12"),
                              ("--episodes", "9" * 400, "--episodes must be an integer in 1..10000, got a 400-digit")):
        code, out, err, tb = run_cli(base + [flag, value])
        assert tb is None and code == 2 and text in err, (flag, value, err)
    code, out, err, tb = run_cli(base + ["--episodes", "5000", "--horizon", "5000"])
    assert code == 2 and "--episodes x --horizon is 25,000,000 steps" in err
    code, out, err, tb = run_cli(["train", "--scenario", "pendulum-2mode", "--out", "/tmp/x", "--noise", "[" * 5000])
    assert code == 2 and "--noise is nested more than 8 levels deep" in err and tb is None


def test_evaluate_one_episode_json_is_valid_and_its_interval_is_null():
    code, out, err, tb = run_cli(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "threshold:20",
                                  "--estimator", "linear", "--episodes", "1", "--horizon", "30", "--json"])
    assert code == 0 and tb is None
    doc = json.loads(out, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert doc["cost_ci95"] is None and math.isfinite(doc["cost_mean"])
    code, out, err, tb = run_cli(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "threshold:20",
                                  "--estimator", "linear", "--episodes", "1", "--horizon", "30"])
    assert code == 0 and "n/a (one episode)" in out and "nan" not in out


def test_a_non_finite_result_exits_non_zero_with_the_reason(monkeypatch):
    import calm_viz.metrics as metrics
    real = metrics.evaluate

    def poisoned(*a, **kw):
        result, record = real(*a, **kw)
        result["cost_mean"] = float("nan")
        diverged = record.diverged.clone()
        diverged[1] = True
        object.__setattr__(record, "diverged", diverged)
        return result, record

    monkeypatch.setattr(metrics, "evaluate", poisoned)
    argv = ["evaluate", "--scenario", "vdp-2mode", "--scheduler", "always", "--estimator", "linear",
            "--episodes", "3", "--horizon", "10"]
    code, out, err, tb = run_cli(argv + ["--json"])
    assert tb is None and code == 1
    doc = json.loads(out, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert doc["cost_mean"] is None and "not finite" in doc["error"] and "episodes 1" in doc["error"]
    assert "calm-viz evaluate: error: the result is not finite (cost_mean = nan)" in err
    code, out, err, tb = run_cli(argv)
    assert code == 1 and "1 of 3 episodes diverged" in err


def test_evaluate_discount_nan_raises():
    """metrics.evaluate is the lead's; a NaN discount must not give a silent NaN J."""
    from calm_viz.metrics import evaluate
    from calm_viz.policies import AlwaysScheduler, LinearEstimator
    s = get_scenario("pendulum-2mode")
    for discount in (float("nan"), float("inf"), 0.0, -1.0, 1.5):
        with pytest.raises(ValueError, match="discount"):
            evaluate(s, AlwaysScheduler(), LinearEstimator(s.system, s.noise), episodes=2, horizon=5, discount=discount)


def test_periodic_and_threshold_schedulers_refuse_non_integers_and_nan():
    from calm_viz.policies import PeriodicScheduler, ThresholdScheduler
    for k in (1.5, float("nan"), float("inf"), 0, -3, True, "2", [1, 2.5], 10 ** 12):
        with pytest.raises(ValueError, match="periodic: period k must be"):
            PeriodicScheduler(k)
    assert PeriodicScheduler(3.0).spec == "periodic:3" and PeriodicScheduler(torch.tensor([1, 2])).k.tolist() == [1, 2]
    for tau in (float("nan"), float("inf"), -1.0, 1e39, True, "x"):
        with pytest.raises(ValueError, match="threshold: tau must be"):
            ThresholdScheduler(tau)
    assert ThresholdScheduler(20).spec == "threshold:20"


SMALL_TRAIN = ["--budget", "tiny", "--starts", "paper", "--val-episodes", "8", "--hidden", "8", "--layers", "1",
               "--n-envs", "16", "--est-batch", "16", "--pretrain-iters", "0"]


def _signal_at_first_report(monkeypatch, *signals):
    """Patch ``calm_viz.train.train`` so that its first progress report (training is under way, in this
    main thread) sends ``signals`` to this process, one after the other: the first once training runs,
    each next one once the one before was handled (the handlers run in this thread)."""
    import calm_viz.train as train_mod
    real_train = train_mod.train
    sent = []

    def handled(done) -> None:
        deadline = time.monotonic() + 60
        while not done():  # the handler runs here, between two bytecodes of this loop
            assert time.monotonic() < deadline, f"signal {sent[-1]} was not handled"

    def train(*a, callback=None, stop=None, **kw):
        def cb(p):
            for sig in signals if not sent else ():
                sent.append(sig)
                os.kill(os.getpid(), sig)
                handled(stop.is_set if len(sent) == 1 else lambda: False)  # a second one raises out of here
            if callback:
                callback(p)
        return real_train(*a, callback=cb, stop=stop, **kw)

    monkeypatch.setattr(train_mod, "train", train)
    return sent


def test_sigterm_during_training_saves_the_best_pair_as_stopped(tmp_path, monkeypatch):
    from calm_viz.checkpoint import read_meta
    sent = _signal_at_first_report(monkeypatch, signal.SIGTERM)
    out = tmp_path / "pair.safetensors"
    previous = signal.getsignal(signal.SIGTERM)
    code, stdout, err, tb = run_cli(["train", "--scenario", "pendulum-2mode", "--eval-episodes", "4", "--out", str(out),
                                     "--quiet", *SMALL_TRAIN, "--outer-iters", "200"], limit=120)
    assert tb is None, tb
    assert sent == [signal.SIGTERM] and signal.getsignal(signal.SIGTERM) is previous  # handlers restored
    assert code == 0 and "SIGTERM: stopping" in err and "(status stopped)" in stdout, (code, stdout, err)
    meta = read_meta(out)
    assert meta["status"] == "stopped" and math.isfinite(meta["metrics"]["cost_mean"])
    load_pair(out)


def test_a_second_ctrl_c_aborts_without_a_traceback(tmp_path, monkeypatch):
    sent = _signal_at_first_report(monkeypatch, signal.SIGINT, signal.SIGINT)
    out = tmp_path / "pair.safetensors"
    previous = signal.getsignal(signal.SIGINT)
    code, stdout, err, tb = run_cli(["train", "--scenario", "vdp-2mode", "--out", str(out), "--quiet", *SMALL_TRAIN,
                                     "--outer-iters", "200"], limit=120)
    assert tb is None, tb
    assert sent == [signal.SIGINT, signal.SIGINT]
    assert code == 130 and "calm-viz train: interrupted" in err and "Traceback" not in err, (code, err)
    assert signal.getsignal(signal.SIGINT) is previous and not out.exists()


def test_a_failed_save_after_training_writes_a_fallback(tmp_path, monkeypatch):
    import errno

    import calm_viz.checkpoint as ck
    real_save = ck.save_pair
    out = tmp_path / "full" / "pair.safetensors"

    def save(pair, path, **kw):
        if str(path) == str(out):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(pair, path, **kw)

    monkeypatch.setattr(ck, "save_pair", save)
    monkeypatch.chdir(tmp_path)
    code, stdout, err, tb = run_cli(["train", "--scenario", "vdp-2mode", "--eval-episodes", "2",
                                     "--out", str(out), "--quiet", *SMALL_TRAIN, "--outer-iters", "1"], limit=120)
    assert tb is None and code == 1, (code, err, tb)
    assert "could not write --out" in err and "No space left on device" in err
    rescued = [p for p in (tmp_path / "full").glob("calm-viz-rescued-vdp-2mode-*.safetensors")]
    assert len(rescued) == 1 and str(rescued[0]) in err
    load_pair(rescued[0])


# ------------------------------------------------------------------------------------------- mixtures
def gen_mixture_args(rng: random.Random):
    k = rng.choice([1, 2, 3, 4, 0, MAX_MODES + 1, 20000]) if rng.random() < 0.2 else rng.choice([1, 2, 3])
    n = rng.choice([1, 2, 4, 0, MAX_DIM + 1]) if rng.random() < 0.1 else rng.choice([1, 2, 4])
    w = [rng.random() + 1e-3 for _ in range(min(k, 20000))]
    total = sum(w) or 1.0
    w = [x / total for x in w]
    means = [[rng.uniform(-5, 5) for _ in range(n)] for _ in range(min(k, 70))]
    covs = []
    for _ in range(min(k, 70)):
        a = torch.randn(n, n, generator=torch.Generator().manual_seed(rng.randrange(2 ** 31)), dtype=torch.float64)
        covs.append((a @ a.T + 0.1 * torch.eye(n, dtype=torch.float64)).tolist())
    bad = rng.randrange(24)
    try:
        _damage(rng, bad, w, means, covs, n)
    except IndexError:  # nothing to damage at that size
        pass
    if bad == 5:
        deep = [1.0]
        for _ in range(rng.choice([4, 50, 5000])):
            deep = [deep]
        w = deep
    elif bad == 6:
        w = rng.choice(["ab", None, {"a": 1}, b"x", object(), 1.0, [], [[1.0]]])
    elif bad == 7:
        means = rng.choice([[[1, 2], [3]], "x", None, [[None, 1]], [[True, False]]])
    elif bad == 9:
        w = [x * 2 for x in w]
    elif bad == 10:
        w = torch.tensor(w[:3]) > 0.1  # a boolean tensor
    elif bad == 11:
        import numpy as np
        w = np.asarray(w)
        means = np.asarray(means) if means and len({len(m) for m in means}) == 1 else means
    elif bad == 12:
        w = [-x for x in w]
    elif bad == 13:
        w = [float("nan")] * len(w)
    return w, means, covs


def _damage(rng, bad, w, means, covs, n):
    if bad == 0:
        w[0] = True
    elif bad == 1:
        w[0] = int("9" * 400)
    elif bad == 2 and means and means[0]:
        means[0][0] = rng.choice([1e39, -1e300, float("nan"), MEAN_MAX * 10, int("9" * 400)])
    elif bad == 3 and covs and n:
        covs[0][0][0] = rng.choice([1e300, COV_MAX * 10, float("inf"), -1.0])
    elif bad == 4 and covs and n >= 2:
        covs[0][0][1] += rng.choice([1e-3, 1e-6, 1e-12]) * max(1.0, abs(covs[0][0][1]))
    elif bad == 8 and covs and n:
        covs[0] = [[0.0] * n for _ in range(n)]


def check_mixture(gm: GaussianMixture) -> str | None:
    g = torch.Generator().manual_seed(0)
    w, modes = gm.sample((16,), g)
    checks = {"sample": w, "mean": gm.mean(), "covariance": gm.covariance(), "posterior": gm.posterior(w),
              "weights": gm.weights}
    for name, t in checks.items():
        if not torch.isfinite(t).all():
            return f"non-finite {name}"
    if not torch.allclose(gm.covs, gm.covs.transpose(-1, -2)):
        return "stored covariances are not symmetric"
    return None


def _api_case(fn, accept=(ValueError,)):
    """Run ``fn`` under the time limit: ('ok', value) | ('error', message) | ('fail', why)."""
    try:
        with time_limit(CASE_LIMIT_S):
            try:
                return "ok", fn()
            except accept as exc:
                msg = str(exc)
                return ("error", msg) if one_line(msg) else ("fail", f"{type(exc).__name__} not one line: {msg[:300]!r}")
    except Hang as exc:
        return "fail", f"HANG {exc}"
    except BaseException as exc:  # noqa: BLE001
        return "fail", f"{type(exc).__name__}: {str(exc)[:200]} <- {traceback.format_exc(limit=-3).splitlines()[-3:]}"


@pytest.mark.parametrize("n", [SAMPLE["mixture"], pytest.param(FULL, marks=pytest.mark.slow)])
def test_mixture_fuzz(n):
    rng = random.Random(5)
    fails = Failures("mixture")
    seen = {"ok": 0, "error": 0}
    for i in range(n):
        args = gen_mixture_args(rng)
        ctor = rng.choice(["init", "normalized", "from_dict"])
        if ctor == "init":
            fn = lambda: GaussianMixture(*args)  # noqa: E731
        elif ctor == "normalized":
            fn = lambda: GaussianMixture.normalized(*args)  # noqa: E731
        else:
            fn = lambda: GaussianMixture.from_dict(dict(zip(("weights", "means", "covs"), args)))  # noqa: E731
        t0 = time.thread_time()  # CPU time: the case's own cost, whatever else the machine runs
        kind, value = _api_case(fn)
        if kind == "ok":
            why = check_mixture(value)
            if why:
                fails.add((i, ctor), why)
        elif kind == "fail":
            fails.add((i, ctor), value)
        if time.thread_time() - t0 > 2.0:
            fails.add((i, ctor), f"took {time.thread_time() - t0:.1f} s of CPU")
        seen[kind if kind != "fail" else "error"] += 1
    fails.check(n)
    assert seen["ok"] > n // 5 and seen["error"] > n // 5, seen


def test_mixture_limits_are_one_line_errors_naming_the_field():
    good = dict(weights=[0.5, 0.5], means=[[0, 0], [1, 1]], covs=[diag(1, 1), diag(1, 1)])
    for change, text in ((dict(weights=[True, False]), r"weights must be numeric, got True \(booleans are not weights\)"),
                         (dict(weights=[int("9" * 400), 1]), "weights holds a number too large for float64 .400 digits"),
                         (dict(means=[[1e39, 0], [1, 1]]), r"means\[0\] must be within \+-1e\+08"),
                         (dict(covs=[diag(1e30, 1), diag(1, 1)]), r"covs\[0\] entries must be within \+-1e\+16"),
                         (dict(weights=[1 / 65] * 65), "at most 64"),
                         (dict(covs=[[[1e6, 5e5], [5e5 + 1.0, 1e6]], diag(1, 1)]), r"covs\[0\] must be symmetric")):
        with pytest.raises(ValueError, match=text):
            GaussianMixture(**{**good, **change})
    # round-off in a large covariance is not asymmetry (relative tolerance); small asymmetry in a tiny one is
    GaussianMixture(**{**good, "covs": [[[1e6, 5e5], [5e5 * (1 + 1e-13), 1e6]], diag(1, 1)]})
    with pytest.raises(ValueError, match="symmetric"):
        GaussianMixture(**{**good, "covs": [[[1e-12, 0], [1e-14, 1e-12]], diag(1, 1)]})
    t0 = time.thread_time()  # refused before any per-mode work (CPU time, not the loaded machine's wall clock)
    with pytest.raises(ValueError, match="at most 64"):
        GaussianMixture([1 / 20000] * 20000, [[0.0]] * 20000, [[[1.0]]] * 20000)
    assert time.thread_time() - t0 < 0.5


# ------------------------------------------------------------------------------------------ scenarios
def _mutate(rng: random.Random, doc, skip=()):
    """A copy of a JSON-like ``doc`` with one random leaf or key damaged (not under a ``skip`` key)."""
    doc = json.loads(json.dumps(doc))
    paths = []

    def walk(node, path):
        if path and path[-1] in skip:
            return
        paths.append(path)
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, path + [k])
        elif isinstance(node, list):
            for i, v in enumerate(node[:6]):
                walk(v, path + [i])
    walk(doc, [])
    path = rng.choice(paths)
    junk = rng.choice([None, True, -1, 0, 1e300, float("nan"), float("inf"), "x", [], {}, [[[[[[1]]]]]],
                       int("9" * 400), "../../etc/passwd", 2 ** 64, -0.0, [1.0] * 200])
    if not path:
        return junk
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if isinstance(parent, dict) and rng.random() < 0.3:
        parent.pop(path[-1])
    else:
        parent[path[-1]] = junk
    return doc


@pytest.mark.parametrize("n", [SAMPLE["scenario"], pytest.param(FULL, marks=pytest.mark.slow)])
def test_scenario_fuzz(n):
    from calm_viz.policies import LinearEstimator, ThresholdScheduler
    from calm_viz.rollout import draw, simulate
    rng = random.Random(7)
    fails = Failures("scenario")
    records = [get_scenario(name).to_dict() for name in PRESET_NAMES]
    seen = {"ok": 0, "error": 0}
    for i in range(n):
        r = rng.random()
        if r < 0.4:
            record = _mutate(rng, rng.choice(records))
            fn = lambda: Scenario.from_dict(record)  # noqa: E731
            case = ("from_dict", str(record)[:200])
        else:
            name = rng.choice(PRESET_NAMES) if rng.random() < 0.95 else rng.choice(["nope", "", None, 3])
            lam = rng.choice([None, 0, 1.0, 45, 1e12]) if rng.random() < 0.8 else rng.choice(
                [-1, float("nan"), float("inf"), 1e39, True, "1", 2 ** 64])
            k = get_scenario(name).noise.n_modes if name in PRESET_NAMES else 2
            weights = rng.choice([None, [1 / k] * k, [2.0] * k]) if rng.random() < 0.8 else rng.choice(
                [[1.0] * (k + 1), [0.0] * k, [True] * k, [float("nan")] * k, [-1.0] + [1.0] * (k - 1), "ab",
                 [int("9" * 400)] * k])
            system = None if rng.random() < 0.8 else rng.choice(["vdp", "vdp-literal", "nope", "", "pendulum"])
            fn = lambda: get_scenario(name, lam=lam, weights=weights, system=system)  # noqa: E731
            case = ("get_scenario", name, lam, str(weights)[:60], system)
        kind, value = _api_case(fn)
        if kind == "ok":
            s = value
            if not (isinstance(s.lam, float) and math.isfinite(s.lam)):
                fails.add((i, case), f"lam {s.lam!r}")
                continue
            d = draw(s, 2, 5, 0)
            rec = simulate(s, ThresholdScheduler(1.0), LinearEstimator(s.system, s.noise), d)
            if not torch.isfinite(rec.x).all() or not torch.isfinite(rec.xhat).all():
                fails.add((i, case), "a rollout of the constructed scenario is not finite")
        elif kind == "fail":
            fails.add((i, case), value)
        seen[kind if kind != "fail" else "error"] += 1
    fails.check(n)
    assert seen["ok"] > n // 10 and seen["error"] > n // 10, seen


# ----------------------------------------------------------------------------------------- checkpoints
CHECKPOINT_KINDS = ("flip", "truncate", "header_size", "header_json", "meta_not_object", "meta_nested", "meta_missing",
                    "hidden_bad", "layers_huge", "dim_bad", "format_bad", "checksum_bad", "scenario_bad",
                    "tensor_nan", "tensor_shape", "tensor_dtype", "tensor_extra", "zero_scale", "empty", "directory",
                    "symlink_missing", "symlink_good", "fifo", "huge_sparse", "foreign_function")


def _raw(path):
    """(header dict, data bytes) of a safetensors file."""
    blob = path.read_bytes()
    size = int.from_bytes(blob[:8], "little")
    return json.loads(blob[8:8 + size]), blob[8 + size:]


def _write_raw(path, header: dict, data: bytes):
    text = json.dumps(header).encode()
    path.write_bytes(len(text).to_bytes(8, "little") + text + data)


def _with_meta(path, out, change):
    header, data = _raw(path)
    meta = json.loads(header["__metadata__"]["calm_viz"])
    meta = change(meta)
    header["__metadata__"]["calm_viz"] = meta if isinstance(meta, str) else json.dumps(meta)
    _write_raw(out, header, data)


def _with_tensors(path, out, change):
    from safetensors.torch import load_file, save_file
    header, _ = _raw(path)
    tensors = load_file(str(path))
    change(tensors)
    save_file(tensors, str(out), metadata=header["__metadata__"])


def make_corrupt(kind: str, good, out, rng: random.Random):
    blob = bytearray(good.read_bytes())
    size = int.from_bytes(blob[:8], "little")
    if kind == "flip":
        for _ in range(rng.choice([1, 1, 3, 20])):
            blob[rng.randrange(len(blob))] ^= 1 << rng.randrange(8)
        out.write_bytes(bytes(blob))
    elif kind == "truncate":
        out.write_bytes(bytes(blob[:rng.randrange(len(blob))]))
    elif kind == "header_size":
        blob[:8] = rng.choice([2 ** 63, 2 ** 40, size + 1, size - 1, 0]).to_bytes(8, "little")
        out.write_bytes(bytes(blob))
    elif kind == "header_json":
        pos = 8 + rng.randrange(size)
        blob[pos] = ord(rng.choice('{}[]",:x\x00'))
        out.write_bytes(bytes(blob))
    elif kind == "meta_not_object":
        _with_meta(good, out, lambda m: json.dumps(rng.choice([[1], "x", 3, None, True])))
    elif kind == "meta_nested":
        _with_meta(good, out, lambda m: "[" * rng.choice([100, 5000, 100000]) + "]" * 3)
    elif kind == "meta_missing":
        _with_meta(good, out, lambda m: {k: v for k, v in m.items() if k != rng.choice(["networks", "scenario", "format", "checksum"])})
    elif kind == "hidden_bad":
        def ch(m):
            m["networks"][rng.choice(["scheduler", "estimator"])]["hidden"] = rng.choice([-1, 0, 1.5, 10 ** 9, "8", None, True])
            return m
        _with_meta(good, out, ch)
    elif kind == "layers_huge":
        def ch(m):
            m["networks"][rng.choice(["scheduler", "estimator"])]["layers"] = rng.choice([200000, -1, 2 ** 64, 0])
            return m
        _with_meta(good, out, ch)
    elif kind == "dim_bad":
        def ch(m):
            m["networks"]["dim"] = rng.choice([3, 0, -2, 10 ** 6, "2", 2.0])
            return m
        _with_meta(good, out, ch)
    elif kind == "format_bad":
        def ch(m):
            m["format"] = rng.choice([0, 99, "2", None, 2.5])
            return m
        _with_meta(good, out, ch)
    elif kind == "checksum_bad":
        def ch(m):
            m["checksum"] = rng.choice(["0" * 64, "", 5, None])
            return m
        _with_meta(good, out, ch)
    elif kind == "scenario_bad":
        _with_meta(good, out, lambda m: {**m, "scenario": _mutate(rng, m["scenario"])})
    elif kind.startswith("tensor_") or kind == "zero_scale":
        def ch(t):
            key = rng.choice(sorted(t))
            if kind == "tensor_nan":
                t[key] = t[key].clone().view(-1).index_fill(0, torch.tensor([0]), float("nan")).view(t[key].shape)
            elif kind == "tensor_shape":
                t[key] = torch.zeros(*(s + 1 for s in t[key].shape)) if t[key].ndim else torch.zeros(2)
            elif kind == "tensor_dtype":
                t[key] = t[key].to(rng.choice([torch.float64, torch.int64, torch.float16]))
            elif kind == "tensor_extra":
                t["scheduler.extra"] = torch.zeros(3)
            else:
                scale = rng.choice([k for k in t if k.endswith("_scale")])
                t[scale] = torch.zeros_like(t[scale])
        _with_tensors(good, out, ch)
        if kind in ("tensor_nan", "tensor_shape", "tensor_dtype", "tensor_extra", "zero_scale"):
            # a consistent checksum, so the loader's own checks must catch it
            from calm_viz.checkpoint import checksum
            from safetensors.torch import load_file
            _with_meta(out, out, lambda m: {**m, "checksum": checksum(load_file(str(out)), m)})
    elif kind == "empty":
        out.write_bytes(b"")
    elif kind == "directory":
        out.mkdir()
    elif kind == "symlink_missing":
        out.symlink_to(out.parent / "nowhere.safetensors")
    elif kind == "symlink_good":
        out.symlink_to(good)
    elif kind == "fifo":
        os.mkfifo(out)
    elif kind == "huge_sparse":
        with open(out, "wb") as f:
            f.write(bytes(blob[:8 + size]))
            f.truncate(300 << 20)
    elif kind == "foreign_function":
        def ch(m):
            m["scenario"]["system"] = "evil"
            m["scenario"]["system_spec"] = {"kind": "nonlinear", "name": "evil", "dim": 2,
                                            "function": f"{__name__}:_foreign_step", "args": {}}
            return m
        _with_meta(good, out, ch)
    return out


def _foreign_step(x, w, **kw):
    """Stands in for arbitrary code a checkpoint should never be able to run (importable as this
    module; it leaves a mark in the environment, which any copy of the module shares)."""
    os.environ["CALM_VIZ_FUZZ_FOREIGN_CALL"] = "1"
    return x + w


def check_loaded(pair) -> str | None:
    n = pair.scenario.system.dim
    e = torch.linspace(-5, 5, 8 * n).reshape(8, n)
    aoi = torch.arange(8)
    with torch.no_grad():
        p = pair.scheduler.transmit_prob(e)
        nxt = pair.estimator(e, aoi)
    if not (torch.isfinite(p).all() and torch.isfinite(nxt).all()):
        return "loaded, but its outputs are not finite"
    return None


def _checkpoint_cases(n: int, kinds):
    return [(i, kinds[i % len(kinds)]) for i in range(n)]


def run_checkpoint_cases(cases, root, good) -> Failures:
    fails = Failures("checkpoint")
    rng = random.Random(3)
    scenario = get_scenario("pendulum-2mode")
    for i, kind in cases:
        out = root / f"case-{kind}-{i}.safetensors"
        make_corrupt(kind, good, out, rng)
        os.environ.pop("CALM_VIZ_FUZZ_FOREIGN_CALL", None)
        use = scenario if rng.random() < 0.5 else None
        kind_, value = _api_case(lambda: load_pair(out, scenario=use), accept=(CheckpointError,))
        if kind_ == "ok":
            why = check_loaded(value)
            if kind == "foreign_function":
                why = why or "loaded a checkpoint that names a function outside calm_viz"
            if why:
                fails.add((i, kind), why)
        elif kind_ == "fail":
            fails.add((i, kind), value)
        if os.environ.pop("CALM_VIZ_FUZZ_FOREIGN_CALL", None):
            fails.add((i, kind), "ran a function named by the checkpoint")
    return fails


@pytest.fixture(scope="module")
def good_pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    good = root / "good.safetensors"
    save_pair(new_pair(get_scenario("pendulum-2mode"), hidden=8, layers=1), good)
    return root, good


@pytest.mark.parametrize("n", [SAMPLE["checkpoint"], pytest.param(FULL, marks=pytest.mark.slow)])
def test_checkpoint_fuzz(n, good_pair):
    """Every corruption kind, drawn at random (each kind is also tested on its own below)."""
    root, good = good_pair
    fails = run_checkpoint_cases(_checkpoint_cases(n, list(CHECKPOINT_KINDS)), root, good)
    fails.check(n)


@pytest.mark.parametrize("kind", CHECKPOINT_KINDS)
def test_checkpoint_corruption_kind(kind, good_pair):
    root, good = good_pair
    fails = run_checkpoint_cases([(1000 + j, kind) for j in range(3)], root, good)
    fails.check(3)


def test_the_good_checkpoint_loads(good_pair):
    root, good = good_pair
    assert check_loaded(load_pair(good)) is None


@pytest.mark.parametrize("eps", [float("nan"), float("inf"), 1e300])
def test_a_scenario_record_with_non_finite_system_args_is_refused(eps):
    record = get_scenario("vdp-2mode").to_dict()
    record["system_spec"]["args"]["eps"] = eps
    with pytest.raises(ValueError):
        Scenario.from_dict(record)
