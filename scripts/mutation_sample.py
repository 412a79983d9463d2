"""Apply one-line mutations to calm_viz, one at a time, and check that the default suite's relevant tests
kill each of them.

    python scripts/mutation_sample.py                # all 36 (about 12 min on the 2-core VM, under load)
    python scripts/mutation_sample.py --only 1 7 22  # some of them
    python scripts/mutation_sample.py --list         # what each one changes

Each mutant replaces one exact fragment of one line (it must occur exactly once in its file), runs
``python -m pytest -x -q`` on the test files listed with it (the default suite's selection: slow tests
stay out), and restores the file in a ``finally`` block whatever happens (Ctrl-C included), then checks
that the file is byte for byte what it was. A mutant is *killed* when a test fails (the first failing
test is named), *survived* when every test passes. Exit status 1 if any survived.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (file, original fragment, mutated fragment, test files, what the mutant gets wrong)
MUTANTS = [
    # rollout: the paper's step order
    ("rollout.py", "e_next=(x - xhat)", "e_next=(x - post)", ["test_rollout.py"],
     "the next-step error computed from the posterior"),
    ("rollout.py", "x0 = (torch.rand(episodes, n, generator=generator) * 2 - 1) * X0_RANGE",
     "x0 = torch.rand(episodes, n, generator=generator) * X0_RANGE", ["test_rollout.py"], "x0 from U[0, 1]"),
    ("rollout.py", "torch.where(d, 0, aoi)", "torch.where(d, 1, aoi)", ["test_rollout.py"],
     "the age restarts at 1 on a transmission"),
    ("rollout.py", "d = (draws.u[t] < p) if sample", "d = (draws.u[t] > p) if sample", ["test_rollout.py", "test_train.py"],
     "sampled decisions transmit with probability 1 - p"),
    ("rollout.py", "err = x_all - post_all", "err = x_all - torch.stack(priors)", ["test_rollout.py"],
     "the cost charged on the prior (before the transmission)"),
    ("rollout.py", "        xhat = _clamp(xhat)\n", "        xhat = xhat\n", ["test_rollout.py", "test_fuzz.py"],
     "a diverging estimate is not clamped"),
    # baselines: offset + threshold
    ("baselines.py", "age = record.aoi[:-1].clamp(max=AOI_CAP)", "age = (record.aoi[:-1] + 1).clamp(max=AOI_CAP)",
     ["test_baselines.py"], "offsets fitted to age + 1"),
    ("baselines.py", "used = (record.delta[1:] < 0.5).float()", "used = (record.delta[1:] > 0.5).float()",
     ["test_baselines.py"], "the refit mask inverted"),
    ("baselines.py", "out[:, k] = torch.where((count[:, k] >= MIN_COUNT).unsqueeze(-1), mean[:, k], fallback)",
     "out[:, k] = mean[:, k]", ["test_baselines.py"], "the MIN_COUNT fallback removed"),
    ("baselines.py", "fixed = torch.tensor([name == LINEAR_START for name in names])",
     "fixed = torch.tensor([name != LINEAR_START for name in names])", ["test_baselines.py", "test_generality.py"],
     "the linear start refitted and the others kept"),
    ("baselines.py", "chosen = J.argmin(0).tolist()", "chosen = J.argmax(0).tolist()",
     ["test_baselines.py", "test_generality.py"], "the worst start chosen per tau"),
    ("baselines.py", "rows = [G @ noise.mean(), G @ noise.mean()] + [G @ noise.means[m]",
     "rows = [G @ noise.mean(), G @ noise.mean()] + [noise.means[m]", ["test_baselines.py", "test_generality.py"],
     "mode starts without the noise gain G"),
    # checkpoint
    ("checkpoint_file.py", 'if doc["format"] == FORMAT_VERSION and not isinstance(doc.get("checksum"), str):', "if False:",
     ["test_checkpoint.py"], "a format-2 checkpoint accepted without its checksum"),
    ("checkpoint_file.py", 'h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())', 'h.update(f"{name}|".encode())',
     ["test_checkpoint.py", "test_pretrained.py"], "the checksum ignores dtypes and shapes"),
    ("checkpoint.py", "if scenario is not None and not scenario.same_system(saved):", "if False:",
     ["test_checkpoint.py"], "a pair loads for another system"),
    ("checkpoint.py", "if saved.system.dim != dim:", "if False:", ["test_checkpoint.py"],
     "networks.dim not checked against the system"),
    # train / PPO
    ("train.py", "return -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()",
     "return -torch.max(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()", ["test_train.py"],
     "torch.min -> torch.max in the clipped PPO loss"),
    ("train.py", "ratio.clamp(1 - clip, 1 + clip) * adv", "ratio.clamp(1 - clip, 1 + 2 * clip) * adv",
     ["test_train.py"], "an asymmetric clip range"),
    ("train.py", "last = delta + gamma * gae_lambda * last", "last = delta + gamma * last", ["test_train.py"],
     "GAE without lambda"),
    ("train.py", "v_next = v_last if t == T - 1 else values[t + 1]", "v_next = 0 * v_last if t == T - 1 else values[t + 1]",
     ["test_train.py"], "no bootstrap at the truncation"),
    ("train.py", "loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent",
     "loss = pg + cfg.vf_coef * v_loss + cfg.ent_coef * ent", ["test_train.py"], "the entropy bonus as a penalty"),
    # noise
    ("noise.py", 'torch.einsum("cij,cj->ci", self.chol[modes], z)', 'torch.einsum("cji,cj->ci", self.chol[modes], z)',
     ["test_noise.py"], "L^T z instead of L z in mixture sampling"),
    ("noise.py", "return self.weights @ self.means", "return self.means.mean(0)", ["test_noise.py"],
     "the unweighted mean of the modes"),
    ("noise.py", "return logw - 0.5 * (maha + logdet + self.dim * math.log(2 * math.pi))",
     "return -0.5 * (maha + logdet + self.dim * math.log(2 * math.pi))", ["test_noise.py"],
     "mode posteriors without the weights"),
    ("noise.py", "return second - torch.outer(m, m)", "return second", ["test_noise.py"],
     "the mixture covariance not centred"),
    # metrics
    ("metrics.py", "weights = discount ** torch.arange(values.shape[0], dtype=torch.float64)",
     "weights = discount ** (1 + torch.arange(values.shape[0], dtype=torch.float64))", ["test_rollout.py"],
     "the discount starts at t = 1"),
    ("metrics.py", "q = float(stdtrit(n - 1, 0.5 + CONFIDENCE / 2))", "q = float(stdtrit(n, 0.5 + CONFIDENCE / 2))",
     ["test_rollout.py"], "the t quantile with n degrees of freedom"),
    ("metrics.py", "mean, half = mean_ci(a - b)", "mean, half = mean_ci(b - a)", ["test_rollout.py"],
     "the paired difference the wrong way round"),
    ("metrics.py", "return self.error + lam * self.sent", "return self.error + lam * self.transmissions",
     ["test_rollout.py"], "lambda priced on the undiscounted count"),
    # policies
    ("policies.py", "return ((e * e).sum(-1) >= self.tau).float()", "return ((e * e).sum(-1) > self.tau).float()",
     ["test_rollout.py"], "threshold: strict >"),
    ("policies.py", "return (t % self.k == 0).float().expand(e.shape[0])",
     "return ((t + 1) % self.k == 0).float().expand(e.shape[0])", ["test_rollout.py"], "periodic: one step early"),
    ("policies.py", "self.offset = (system.noise_gain.double() @ noise.mean()).float()",
     "self.offset = noise.mean().float()", ["test_rollout.py"], "linear estimator without the noise gain G"),
    ("policies.py", "ramp = (aoi.clamp(max=AOI_CAP).float() / AOI_CAP).unsqueeze(-1)",
     "ramp = (aoi.float() / AOI_CAP).unsqueeze(-1)", ["test_rollout.py", "test_generality.py"],
     "an unbounded age feature"),
    # scenarios
    ("scenarios.py", 'for k in ("weights", "means", "covs")}', 'for k in ("weights", "covs")}', ["test_identity.py"],
     "the scenario key without the means"),
    ("scenarios.py", "if len(w) != self.noise.n_modes:", "if False:", ["test_cli.py", "test_identity.py"],
     "a wrong number of weights accepted"),
    ("scenarios.py", "p.lam if lam is None else lam, p.description", "p.lam, p.description", ["test_rollout.py", "test_identity.py"],
     "a lambda override ignored"),
]


def run_one(i: int, timeout: float) -> tuple[str, str, float]:
    """(status, killed by, seconds) of mutant ``i`` (1-based)."""
    file, old, new, tests, _ = MUTANTS[i - 1]
    path = ROOT / "calm_viz" / file
    original = path.read_bytes()
    text = original.decode()
    if text.count(old) != 1:
        return "not applied", f"fragment found {text.count(old)} times", 0.0
    t0 = time.perf_counter()
    try:
        path.write_text(text.replace(old, new))
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *[f"tests/{t}" for t in tests]]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        try:
            proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "killed", "timeout", time.perf_counter() - t0
    finally:
        path.write_bytes(original)
        assert path.read_bytes() == original, f"{path} was not restored"
    seconds = time.perf_counter() - t0
    if proc.returncode == 0:
        return "SURVIVED", "", seconds
    failed = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", proc.stdout, re.M)
    return "killed", failed[0] if failed else f"pytest exit {proc.returncode}", seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", type=int, metavar="N", help="mutant numbers (1-based)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant")
    args = ap.parse_args()
    chosen = args.only or range(1, len(MUTANTS) + 1)
    if args.list:
        for i in chosen:
            file, old, new, tests, what = MUTANTS[i - 1]
            print(f"{i:>2} {file}: {what}\n     {old!r}\n  -> {new!r}\n     tests: {', '.join(tests)}")
        return 0
    print(f"| # | file | mutant | result | killed by | s |\n|---|---|---|---|---|---|", flush=True)
    survived = 0
    for i in chosen:
        status, by, seconds = run_one(i, args.timeout)
        survived += status != "killed"
        file, _, _, _, what = MUTANTS[i - 1]
        print(f"| {i} | {file} | {what} | {status} | {by} | {seconds:.0f} |", flush=True)
    print(f"\n{len(list(chosen)) - survived} of {len(list(chosen))} mutants killed")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
