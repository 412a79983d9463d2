"""CALM conditioned on the setting: one pair per system for every lambda and mixture weights in a box.

A dedicated pair is trained for one setting (lambda, weights). A **conditioned pair** reads the
setting ``c = (log lambda, weights)`` besides its usual inputs, so one pair answers every slider
position of the dashboard inside its :class:`Box`.

Architecture (concatenation; see ``docs/conditioned.md``). ``phi(c)`` is the setting scaled to
[-1, 1] (log lambda over the box's range, the weights centred), followed by the one-hot of the
*expert* the gate picks:

* **gate** ``g(phi) -> S`` relative log costs, one per *expert*: the S offset + threshold starts (the
  linear estimator, kept as it is, i.e. threshold + linear; the mixture mean and each mode's mean, with
  their offsets refitted: :func:`calm_viz.baselines.start_offsets`);
  the pair uses the expert of lowest predicted cost (a hard argmin of smooth curves, so a setting never
  gets a blend of two incompatible "silence means mode m" answers, and the switch lies where the
  curves cross); its own size (``ConditionedConfig.gate_hidden`` x ``gate_layers``: 128 x 3, wider than
  the other heads, because its picks must be right to about 1% between settings it was fitted at;
  checkpoints from before have 64 x 2);
* **scheduler** ``sigmoid(net([e / e_scale, phi]) + a_s(c) ||e||^2 + b_s(c))``: ``(a_s, b_s)`` from a
  head on ``phi`` per expert (``a = SHARPNESS / tau``), so any threshold is held exactly;
* **estimator** ``f(xhat, 0) + G E_c[w] + T_s(c)[aoi] + net([input(xhat), aoi features, phi])``: the
  per-age table ``T_s`` from a head on ``(phi, aoi features)`` per expert.

Because ``phi`` enters the two nets by concatenation in their first layer, a conditioned pair *bound*
at one setting (:meth:`ConditionedPair.at`) is exactly an ordinary :class:`~calm_viz.checkpoint.Pair`
(a :class:`~calm_viz.policies.LearnedScheduler` and a :class:`~calm_viz.policies.ResidualEstimator`
whose first-layer bias absorbs ``W phi``): the rollout, the landscape, the dashboard and warm-started
training use it like any other pair, at no extra cost per step.

Training (:mod:`calm_viz.train_conditioned`) starts from the closed form and then runs CALM's
alternation on settings drawn from the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .baselines import LINEAR_START
from .checkpoint_file import FORMAT_VERSION, RESERVED, CheckpointError, load_part, versions, write_checkpoint
from .config import LAM_MAX, describe_box
from .policies import (AOI_CAP, AOI_ONEHOT, BOUND, THRESHOLD_SHARPNESS, LearnedScheduler, Pair, ResidualEstimator,
                       aoi_basis, forward_linears, mlp, resolve_inputs)
from .scenarios import Scenario

BOX_LAM_MIN = 1e-3
"""The smallest lambda a box may start at (log lambda is an input)."""
THRESHOLDS_ONCE = True
"""In inference mode a :class:`Batch` computes each episode's threshold once, not at every step
(``benchmarks/refine.py`` times both)."""
AROUND = 10.0
"""A scenario's default box spans its lambda / AROUND .. its lambda x AROUND."""


@dataclass(frozen=True)
class Box:
    """The settings a conditioned pair is trained for: lambda log-uniform in ``lam`` and the weights
    uniform on the simplex within per-mode bounds ``weight_lo[m] <= w_m <= weight_hi[m]``."""

    lam: tuple[float, float]
    weight_lo: tuple[float, ...]
    weight_hi: tuple[float, ...]

    def __post_init__(self):
        lo, hi = (float(v) for v in self.lam)
        if not (math.isfinite(lo) and math.isfinite(hi) and BOX_LAM_MIN <= lo < hi <= LAM_MAX):
            raise ValueError(f"box lam must be [lo, hi] with {BOX_LAM_MIN:g} <= lo < hi <= {LAM_MAX:g}, got {self.lam}")
        wlo, whi = tuple(float(v) for v in self.weight_lo), tuple(float(v) for v in self.weight_hi)
        if len(wlo) != len(whi) or not wlo:
            raise ValueError("box weight_lo and weight_hi must have one entry per mode")
        for m, (a, b) in enumerate(zip(wlo, whi)):
            if not (math.isfinite(a) and math.isfinite(b) and 0.0 <= a <= b <= 1.0):
                raise ValueError(f"box weight bounds of mode {m + 1} must satisfy 0 <= lo <= hi <= 1, got [{a}, {b}]")
        if sum(wlo) > 1.0 + 1e-9 or sum(whi) < 1.0 - 1e-9:
            raise ValueError("box weight bounds leave no point of the simplex (sum of lo > 1 or sum of hi < 1)")
        object.__setattr__(self, "lam", (lo, hi))
        object.__setattr__(self, "weight_lo", wlo)
        object.__setattr__(self, "weight_hi", whi)

    @classmethod
    def full(cls, lam: tuple[float, float], modes: int) -> "Box":
        return cls(lam, (0.0,) * modes, (1.0,) * modes)

    @classmethod
    def around(cls, lam: float, modes: int) -> "Box":
        """The default box of a scenario: lambda from AROUND^-1 to AROUND times its own, any weights."""
        if not lam > 0:
            raise ValueError(f"a box around lambda {lam:g} is empty; give the box's lambda range (--box-lam LO HI)")
        return cls.full((max(lam / AROUND, BOX_LAM_MIN), min(lam * AROUND, LAM_MAX)), modes)

    @classmethod
    def from_doc(cls, doc, modes: int, source: str = "conditioned") -> "Box":
        """A box from a scenario file's ``[conditioned]`` table: ``lam = [lo, hi]`` and optionally
        ``weight_lo``/``weight_hi`` (one per mode; default 0 and 1)."""
        if not isinstance(doc, dict) or "lam" not in doc or set(doc) - {"lam", "weight_lo", "weight_hi"}:
            raise ValueError(f"{source} must be a table with lam = [lo, hi] and optional weight_lo, weight_hi")
        try:
            lam = tuple(float(v) for v in doc["lam"])
            lo = tuple(float(v) for v in doc.get("weight_lo", (0.0,) * modes))
            hi = tuple(float(v) for v in doc.get("weight_hi", (1.0,) * modes))
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{source}: lam, weight_lo and weight_hi must be lists of numbers") from None
        if len(lam) != 2 or len(lo) != modes or len(hi) != modes:
            raise ValueError(f"{source}: lam needs 2 numbers, weight_lo and weight_hi one per mode ({modes})")
        try:
            return cls(lam, lo, hi)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    @property
    def modes(self) -> int:
        return len(self.weight_lo)

    def contains(self, lam: float, weights, tol: float = 1e-6) -> bool:
        w = [float(v) for v in weights]
        if len(w) != self.modes or not (self.lam[0] * (1 - tol) <= lam <= self.lam[1] * (1 + tol)):
            return False
        return all(a - tol <= v <= b + tol for v, a, b in zip(w, self.weight_lo, self.weight_hi))

    def sample(self, count: int, generator: torch.Generator, faces: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``count`` settings: lambda (count,) log-uniform and weights (count, M) uniform on the simplex
        within the bounds (Dirichlet(1) draws, rejected outside them). With ``faces``, near the simplex's
        faces instead: one mode's weight of each uniform draw (a random mode) shrunk by u^3 (u uniform),
        the draw normalised again (with 4 modes, some w_m < 0.01 in 12% of uniform draws and in 44% of
        these)."""
        lo, hi = math.log(self.lam[0]), math.log(self.lam[1])
        lam = torch.exp(lo + (hi - lo) * torch.rand(count, generator=generator, dtype=torch.float64))
        wlo = torch.tensor(self.weight_lo, dtype=torch.float64)
        whi = torch.tensor(self.weight_hi, dtype=torch.float64)
        out, have = [], 0
        for _ in range(10_000):
            e = -torch.log(torch.rand(4 * count + 16, self.modes, generator=generator, dtype=torch.float64))
            if faces:
                m = torch.randint(self.modes, (len(e),), generator=generator)
                shrink = torch.rand(len(e), generator=generator, dtype=torch.float64) ** 3
                e[torch.arange(len(e)), m] *= shrink
            w = e / e.sum(1, keepdim=True)
            w = w[((w >= wlo) & (w <= whi)).all(1)]
            out.append(w)
            have += len(w)
            if have >= count:
                break
        else:
            raise ValueError("box: the weight bounds hold too small a part of the simplex to sample")
        return lam, torch.cat(out)[:count]

    def centre(self) -> tuple[float, ...]:
        """A point inside the weight bounds: each weight the same share of the way from lo to hi."""
        lo, hi = self.weight_lo, self.weight_hi
        span = sum(hi) - sum(lo)
        share = (1.0 - sum(lo)) / span if span > 0 else 0.0
        return tuple(a + share * (b - a) for a, b in zip(lo, hi))

    def features(self, lam, weights) -> torch.Tensor:
        """phi without the expert one-hot: (..., 1 + M) in [-1, 1]."""
        lam = torch.as_tensor(lam, dtype=torch.float64)
        w = torch.as_tensor(weights, dtype=torch.float64)
        lo, hi = math.log(self.lam[0]), math.log(self.lam[1])
        u = (2 * (torch.log(lam) - lo) / (hi - lo) - 1).unsqueeze(-1)
        return torch.cat((u, 2 * w - 1), dim=-1).float()

    def to_dict(self) -> dict:
        return {"lam": list(self.lam), "weight_lo": list(self.weight_lo), "weight_hi": list(self.weight_hi)}

    @classmethod
    def from_dict(cls, d: dict) -> "Box":
        if not isinstance(d, dict) or set(d) != {"lam", "weight_lo", "weight_hi"}:
            raise ValueError("box must be an object with exactly lam, weight_lo and weight_hi")
        return cls(tuple(d["lam"]), tuple(d["weight_lo"]), tuple(d["weight_hi"]))

    def describe(self) -> str:
        return describe_box(self.lam, self.weight_lo, self.weight_hi)


@dataclass(frozen=True)
class Setting:
    """One point of a box: lambda and the mixture weights."""

    lam: float
    weights: tuple[float, ...]


class ConditionedPair(nn.Module):
    """The networks of a conditioned pair (module docstring), for one system and mixture shape.

    ``scenario`` is the reference scenario (system, mode means and covariances); its lambda and
    weights are ignored in favour of the setting. ``experts`` names the gate's choices.
    """

    def __init__(self, scenario: Scenario, box: Box, experts: tuple[str, ...], hidden: int = 64, layers: int = 2,
                 head_hidden: int = 64, e_scale=None, x_scale=None, inputs: str = "auto",
                 gate_hidden: int | None = None, gate_layers: int = 2):
        super().__init__()
        if box.modes != scenario.noise.n_modes:
            raise ValueError(f"box has {box.modes} modes, scenario {scenario.name!r} has {scenario.noise.n_modes}")
        n = scenario.system.dim
        self.scenario, self.box, self.experts = scenario, box, tuple(experts)
        self.dim, self.hidden, self.layers, self.head_hidden = n, hidden, layers, head_hidden
        self.gate_hidden, self.gate_layers = gate_hidden or head_hidden, gate_layers
        self.inputs = resolve_inputs(inputs, scenario.system)
        S = len(self.experts)
        self.n_phi = 1 + box.modes
        self.n_ctx = self.n_phi + S
        self.gate = mlp(self.n_phi, S, self.gate_hidden, gate_layers)
        self.quad_head = mlp(self.n_phi, 2 * S, head_hidden, 2)
        self.table_head = mlp(self.n_phi + AOI_ONEHOT + 1, S * n, head_hidden, 3)
        self.sched_net = mlp(n + self.n_ctx, 1, hidden, layers)
        n_x = 0 if self.inputs == "age" else n
        self.est_net = mlp(n_x + AOI_ONEHOT + 1 + self.n_ctx, n, hidden, layers)
        for net in (self.sched_net, self.est_net):
            nn.init.zeros_(net.linears[-1].weight)
            nn.init.zeros_(net.linears[-1].bias)
        self.register_buffer("e_scale", torch.ones(n) if e_scale is None else torch.as_tensor(e_scale, dtype=torch.float32))
        self.register_buffer("x_scale", torch.ones(n) if x_scale is None else torch.as_tensor(x_scale, dtype=torch.float32))
        self.register_buffer("x_seen", torch.zeros(n))
        self.register_buffer("aoi_basis", aoi_basis(), persistent=False)
        self.register_buffer("gain", scenario.system.noise_gain.double() @ scenario.noise.means.T.double(),
                             persistent=False)  # (n, M): G mu_m per mode
        self.register_buffer("refitted", torch.tensor([e != LINEAR_START for e in self.experts], dtype=torch.float32),
                             persistent=False)

    # --------------------------------------------------------------------------- the setting's parts
    def context(self, lam, weights, expert: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(phi with the expert one-hot (..., n_ctx), expert index (...,)) for settings; the gate
        picks the expert unless ``expert`` is given."""
        phi = self.box.features(lam, weights)
        if expert is None:
            with torch.no_grad():
                expert = forward_linears(self.gate, phi).argmin(-1)  # the lowest predicted cost
        onehot = nn.functional.one_hot(expert, len(self.experts)).float()
        return torch.cat((phi, onehot), dim=-1), expert

    def quad(self, ctx: torch.Tensor, expert: torch.Tensor, tau_shift: torch.Tensor | None = None) -> torch.Tensor:
        """(..., 2): the scheduler's (a, b) for each setting's expert (a = SHARPNESS / tau), with log tau
        moved by ``tau_shift`` where given."""
        out = forward_linears(self.quad_head, ctx[..., :self.n_phi]).reshape(*ctx.shape[:-1], -1, 2)
        out = out.gather(-2, expert[..., None, None].expand(*expert.shape, 1, 2)).squeeze(-2)
        log_tau = out[..., 0] if tau_shift is None else out[..., 0] + tau_shift
        a = THRESHOLD_SHARPNESS * torch.exp(-log_tau)
        return torch.stack((a, out[..., 1] - THRESHOLD_SHARPNESS), dim=-1)

    def log_tau(self, ctx: torch.Tensor) -> torch.Tensor:
        """(..., S) every expert's log threshold (for distillation)."""
        return forward_linears(self.quad_head, ctx[..., :self.n_phi]).reshape(*ctx.shape[:-1], -1, 2)[..., 0]

    def tables(self, ctx: torch.Tensor, weights) -> torch.Tensor:
        """(..., S, AOI_CAP + 1, n): every expert's per-age offset beyond the linear estimator's
        ``G E_c[w]``: its start's offset (the mixture mean, or ``G mu_m`` for "mode m") minus
        ``G E_c[w]``, plus the table head's correction (zero-mean at initialisation)."""
        phi = ctx[..., :self.n_phi]
        lead = phi.shape[:-1]
        A = AOI_CAP + 1
        inp = torch.cat((phi[..., None, :].expand(*lead, A, self.n_phi), self.aoi_basis.expand(*lead, A, -1)), dim=-1)
        out = forward_linears(self.table_head, inp).reshape(*lead, A, len(self.experts), self.dim).movedim(-2, -3)
        out = out * self.refitted[:, None, None]  # the linear expert keeps G E_c[w]: threshold + linear
        return out + (self.start_offsets(weights) - self.mean_offset(weights)[..., None, :])[..., None, :]

    def start_offsets(self, weights) -> torch.Tensor:
        """(..., S, n): each expert's starting offset, as in :func:`calm_viz.baselines.start_offsets`."""
        mean = self.mean_offset(weights)
        modes = self.gain.T.float().expand(*mean.shape[:-1], -1, -1)             # (..., M, n)
        return torch.cat((mean[..., None, :], mean[..., None, :], modes), dim=-2)

    def table(self, ctx: torch.Tensor, expert: torch.Tensor, weights) -> torch.Tensor:
        """(..., AOI_CAP + 1, n): the chosen expert's table per setting."""
        t = self.tables(ctx, weights)
        idx = expert[..., None, None, None].expand(*expert.shape, 1, *t.shape[-2:])
        return t.gather(-3, idx).squeeze(-3)

    def mean_offset(self, weights) -> torch.Tensor:
        """G E_c[w] per setting: (..., n)."""
        return (torch.as_tensor(weights, dtype=torch.float64) @ self.gain.T).float()

    # ------------------------------------------------------------------------------------- binding
    def scenario_at(self, lam: float, weights) -> Scenario:
        return self.scenario.with_lam(float(lam)).with_weights([float(w) for w in weights])

    def at(self, lam: float, weights, name: str | None = None, *, expert: int | None = None,
           tau_shift: float = 0.0, table: torch.Tensor | None = None, nets: bool = True) -> Pair:
        """The ordinary pair this conditioned pair is at one setting (exactly: see the module docstring).
        ``expert`` overrides the gate's choice, ``tau_shift`` moves the log threshold and ``table``
        (AOI_CAP + 1, n) replaces the per-age offsets (whole offsets; :func:`calm_viz.refine.refined_at`);
        ``nets=False`` switches the scheduler's and the estimator's networks off (their last layers zeroed:
        the expert's threshold and offsets alone, the closed form's structure)."""
        scenario = self.scenario_at(lam, weights)
        if name is not None:
            from dataclasses import replace
            scenario = replace(scenario, name=name)
        w = scenario.noise.weights
        with torch.no_grad():
            ctx, expert = self.context(torch.tensor(scenario.lam), w, None if expert is None else torch.tensor(expert))
            n = self.dim
            sched = LearnedScheduler(n, self.hidden, self.layers, self.e_scale.clone())
            _bind_first(sched.net, self.sched_net, n, ctx)
            sched.quad.copy_(self.quad(ctx, expert, torch.tensor(float(tau_shift)) if tau_shift else None))
            est = ResidualEstimator(scenario.system, scenario.noise, self.hidden, self.layers, self.x_scale.clone(),
                                    self.inputs)
            n_in = est.net.linears[0].in_features
            _bind_first(est.net, self.est_net, n_in, ctx)
            est.age_offset.copy_(self.table(ctx, expert, w) if table is None else table - self.mean_offset(w))
            est.x_seen.copy_(self.x_seen)
            if not nets:
                for last in (sched.net.linears[-1], est.net.linears[-1]):
                    last.weight.zero_()
                    last.bias.zero_()
        sched.eval()
        est.eval()
        own = {k: v for k, v in getattr(self, "meta", {}).items() if k != "history"}
        meta = {**own, "source": own.get("source", "conditioned"), "kind": "conditioned", "box": self.box.to_dict(),
                "setting": {"lam": scenario.lam, "weights": w.tolist()}, "expert": self.experts[int(expert)]}
        return Pair(sched, est, scenario, meta)

    def at_scenario(self, scenario: Scenario, where: str = "conditioned pair") -> Pair:
        """:meth:`at` the scenario's lambda and weights; its mixture's modes must be this pair's and its
        setting inside the box (CheckpointError otherwise)."""
        ref, noise = self.scenario.noise, scenario.noise
        if (noise.n_modes != ref.n_modes or (noise.means - ref.means).abs().max() > 1e-6
                or (noise.covs - ref.covs).abs().max() > 1e-6):
            raise CheckpointError(f"{where} is conditioned on the weights of other mixture modes than scenario "
                                  f"{scenario.name!r}'s")
        w = noise.weights.tolist()
        if not self.box.contains(scenario.lam, w):
            raise CheckpointError(f"{where}: scenario {scenario.name!r} (lambda {scenario.lam:g}, weights "
                                  f"{', '.join(f'{v:.3g}' for v in w)}) is outside the pair's box ({self.box.describe()})")
        return self.at(scenario.lam, w, name=scenario.name)

    # ----------------------------------------------------------------------- batched (per episode)
    def batch(self, lam: torch.Tensor, weights: torch.Tensor) -> "Batch":
        """Scheduler and estimator over N episodes with a setting each (training rollouts)."""
        return Batch(self, lam, weights)


def vertex(J: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Per row of J (..., P) on the uniform grid x (P,): the vertex of the parabola through the best
    point and its neighbours (the best point itself at the ends or where the curve is not convex)."""
    k = J.argmin(-1)
    kk = k.clamp(1, len(x) - 2)
    y0, y1, y2 = (J.gather(-1, (kk + d)[..., None]).squeeze(-1) for d in (-1, 0, 1))
    h = float(x[1] - x[0])
    curv = y0 - 2 * y1 + y2
    shift = torch.where(curv > 0, 0.5 * h * (y0 - y2) / torch.where(curv > 0, curv, torch.ones_like(curv)),
                        torch.zeros_like(curv))
    return torch.where(k == kk, x[kk] + shift.clamp(-h, h), x[k])


def _bind_first(target: nn.Sequential, source: nn.Sequential, n_in: int, ctx: torch.Tensor) -> None:
    """Copy ``source`` into ``target`` with the first layer's context columns folded into its bias."""
    for t, s in zip(target.linears, source.linears):
        if t is target.linears[0]:
            t.weight.copy_(s.weight[:, :n_in])
            t.bias.copy_(s.bias + s.weight[:, n_in:] @ ctx)
        else:
            t.weight.copy_(s.weight)
            t.bias.copy_(s.bias)


class Batch:
    """A conditioned pair over N episodes, each with its own setting: ``.scheduler`` and
    ``.estimator`` follow the rollout's protocols (differentiable, for PPO and the estimator's
    gradient steps); ``ctx`` (N, n_ctx) and ``lam`` (N,) per episode. ``expert`` (N,) overrides the
    gate and ``tau_shift`` (N,) moves each episode's log threshold (the box refinement's probes);
    ``tables`` (N, AOI_CAP + 1, n) replaces each episode's per-age offsets beyond ``G E_c[w]`` and
    ``nets`` (N,) scales both networks' outputs (0: off, as ``at(nets=False)``;
    :func:`calm_viz.refine.refined_at`'s candidates)."""

    def __init__(self, pair: ConditionedPair, lam: torch.Tensor, weights: torch.Tensor,
                 expert: torch.Tensor | None = None, tau_shift: torch.Tensor | None = None,
                 tables: torch.Tensor | None = None, nets: torch.Tensor | None = None):
        self.pair, self.lam, self.weights = pair, lam.double(), weights.double()
        self.ctx, self.expert = pair.context(self.lam, self.weights, expert)
        self.tau_shift, self.tables, self.nets = tau_shift, tables, nets
        # in inference mode (evaluation, refining, the finishing stages) the heads cannot move: each
        # episode's threshold is computed once, not at every step (a third of a rollout's time)
        once = THRESHOLDS_ONCE and torch.is_inference_mode_enabled()
        self._quad = pair.quad(self.ctx, self.expert, tau_shift) if once else None
        self.scheduler = _BatchScheduler(self)
        self.estimator = _BatchEstimator(self)

    def logits(self, e: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Scheduler logits for errors ``e`` (B, n) of episodes ``rows`` (B,) (default: all, in order)."""
        p = self.pair
        pick = (lambda v: v) if rows is None else (lambda v: None if v is None else v[rows])  # noqa: E731
        ctx = pick(self.ctx)
        quad = p.quad(ctx, pick(self.expert), pick(self.tau_shift)) if self._quad is None else pick(self._quad)
        out = forward_linears(p.sched_net, torch.cat((e / p.e_scale, ctx), dim=-1)).squeeze(-1)
        if self.nets is not None:
            out = out * pick(self.nets)
        return out + quad[..., 0] * (e * e).sum(-1) + quad[..., 1]


class _BatchScheduler:
    def __init__(self, batch: Batch):
        self.b = batch
        self.dim = batch.pair.dim

    def logits(self, e, rows=None):
        return self.b.logits(e, rows)

    def transmit_prob(self, e, t=None, aoi=None):
        return torch.sigmoid(self.b.logits(e))


class _BatchEstimator:
    def __init__(self, batch: Batch):
        p = batch.pair
        self.b, self.system = batch, p.scenario.system
        self.offset = p.mean_offset(batch.weights)
        self.refresh()

    def refresh(self) -> None:
        """Recompute the per-episode tables (after a parameter update)."""
        p = self.b.pair
        self.table = p.table(self.b.ctx, self.b.expert, self.b.weights) if self.b.tables is None else self.b.tables

    def __call__(self, xhat, aoi):
        p = self.b.pair
        idx = aoi.clamp(max=AOI_CAP)
        rows = torch.arange(xhat.shape[0])
        parts = [] if p.inputs == "age" else [est_input(p, xhat)]
        inp = torch.cat(parts + [p.aoi_basis.index_select(0, idx), self.b.ctx], dim=-1)
        net = forward_linears(p.est_net, inp)
        plus = self.offset + self.table[rows, idx] + (net if self.b.nets is None else net * self.b.nets[:, None])
        return self.system.predict(xhat, plus=plus)


def est_input(p: ConditionedPair, xhat: torch.Tensor) -> torch.Tensor:
    """What the estimator net reads of ``xhat`` (``inputs`` paper or bounded)."""
    u = xhat / p.x_scale
    return BOUND * torch.tanh(u / BOUND) if p.inputs == "bounded" else u


# -------------------------------------------------------------------------------------- checkpoints
def save_conditioned(pair: ConditionedPair, path, *, overwrite: bool = True):
    """Save a conditioned pair as a checkpoint (``kind`` ``conditioned``: the reference scenario,
    the box, the experts, the network sizes and ``pair.meta``); see :mod:`calm_viz.checkpoint`."""
    tensors = {f"conditioned.{k}": v.detach().contiguous() for k, v in pair.state_dict().items()}
    doc = {"format": FORMAT_VERSION, "kind": "conditioned", "scenario": pair.scenario.to_dict(),
           "box": pair.box.to_dict(),
           "networks": {"dim": pair.dim, "scheduler": {"hidden": pair.hidden, "layers": pair.layers},
                        "estimator": {"hidden": pair.hidden, "layers": pair.layers, "inputs": pair.inputs},
                        "heads": {"hidden": pair.head_hidden, "gate_hidden": pair.gate_hidden,
                                  "gate_layers": pair.gate_layers}, "experts": list(pair.experts)},
           "versions": versions(),
           **{k: v for k, v in getattr(pair, "meta", {}).items() if k not in RESERVED}}
    return write_checkpoint(tensors, doc, path, overwrite=overwrite)


def from_checkpoint(path, doc: dict, scenario: Scenario, tensors: dict) -> ConditionedPair:
    """The networks of a conditioned checkpoint (validated metadata, verified tensors)."""
    net = doc["networks"]
    try:
        box = Box.from_dict(doc["box"])
        heads = net["heads"]
        sizes = (tuple(net["experts"]), net["scheduler"]["hidden"], net["scheduler"]["layers"], heads["hidden"])
        gate = {"gate_hidden": heads.get("gate_hidden", heads["hidden"]), "gate_layers": heads.get("gate_layers", 2)}

        def build() -> ConditionedPair:
            return ConditionedPair(scenario, box, *sizes, inputs=net["estimator"]["inputs"], **gate)
        with torch.device("meta"):  # the record's errors, before anything is allocated
            build()
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has an invalid conditioned record ({str(exc)[:200]})") from None
    if scenario.system.dim != net["dim"]:
        raise CheckpointError(f"checkpoint {str(path)!r}: networks.dim {net['dim']} does not match its system's "
                              f"dimension {scenario.system.dim}")
    pair = load_part(path, "conditioned.", build, tensors)
    pair.meta = {k: v for k, v in doc.items() if k not in ("format", "scenario", "networks", "checksum")}
    pair.eval()
    return pair
