import re
import numpy as np
import pytest
import torch

from calm_viz.systems import (BOEING_A, BOEING_B, LQR_DISCOUNT, discounted_lqr, get_system, inverted_pendulum,
                              linear_system, nonlinear_system, trajectory_tracking, van_der_pol)

CONTROLLED = {
    "pendulum": ([[1.0, 0.05], [9.81 / 0.5 * 0.05, 1.0 - 0.1 / (0.15 * 0.25) * 0.05]], [[0.0], [0.05 / (0.15 * 0.25)]]),
    "tracking": ([[1.0, 2.0], [0.0, 1.0 - 0.04 * 0.05]], [[0.0], [0.05]]),
    "boeing747": (BOEING_A, BOEING_B),
}


@pytest.mark.parametrize("name", CONTROLLED)
def test_lqr_solves_discounted_riccati_and_stabilises(name):
    A, B = (np.array(m, dtype=float) for m in CONTROLLED[name])
    K, P = discounted_lqr(A, B)
    g = LQR_DISCOUNT
    Q, R = np.eye(A.shape[0]), np.eye(B.shape[1])
    rhs = Q + g * A.T @ P @ A - g * g * A.T @ P @ B @ np.linalg.solve(R + g * B.T @ P @ B, B.T @ P @ A)
    assert np.abs(P - rhs).max() < 1e-8 * max(1.0, np.abs(P).max())
    assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    assert np.allclose(K, -g * np.linalg.solve(R + g * B.T @ P @ B, B.T @ P @ A))
    system = get_system(name)
    assert max(abs(np.linalg.eigvals(A + B @ K))) < 1.0
    assert np.allclose(system.closed_loop.numpy(), A + B @ K, atol=1e-6)
    assert system.dim == A.shape[0]


def test_pendulum_step_by_hand():
    s = inverted_pendulum()
    K = s.lqr_gain
    x = np.array([0.2, -0.1])
    w = np.array([0.5, -0.3])
    A = np.array([[1.0, 0.05], [0.981, 1.0 - 0.1 * 0.05 / 0.0375]])
    B = np.array([0.0, 0.05 / 0.0375])
    u = (K @ x).item()
    expected = A @ x + B * u + w
    got = s.step(torch.tensor(x[None], dtype=torch.float32), torch.tensor(w[None], dtype=torch.float32))
    assert got.shape == (1, 2)
    assert np.allclose(got.numpy()[0], expected, atol=1e-6)


def test_vdp_standard_and_literal_step_by_hand():
    x = torch.tensor([[0.5, -1.0]])
    w = torch.tensor([[2.0, 3.0]])
    mu, eps = 0.025, 0.05
    std = van_der_pol().step(x, w)[0]
    assert torch.allclose(std, torch.tensor([0.5 + eps * (-1.0 + 2.0),
                                            -1.0 + eps * (mu * (1 - 0.25) * -1.0 - 0.5 + 3.0)]))
    lit = van_der_pol(literal=True).step(x, w)[0]
    assert torch.allclose(lit, torch.tensor([0.5 + eps * (-1.0 + 2.0),
                                            -1.0 + eps * (mu * (1 - 0.25) * -1.0 + 1.0 + 3.0)]))
    assert torch.allclose(van_der_pol().noise_gain, eps * torch.eye(2))


@pytest.mark.parametrize("name", CONTROLLED)
def test_controlled_step_equals_the_printed_matrices_with_u_equal_Kx(name):
    """x+ = A x + B u + w with u = K x, A and B typed from the paper's appendix (above)."""
    A, B = (np.array(m, dtype=float) for m in CONTROLLED[name])
    K, _ = discounted_lqr(A, B)
    n = A.shape[0]
    x = np.linspace(-0.7, 0.9, n)
    w = np.linspace(0.3, -0.2, n)
    expected = A @ x + B @ (K @ x) + w
    got = get_system(name).step(torch.tensor(x[None], dtype=torch.float32), torch.tensor(w[None], dtype=torch.float32))
    assert got.shape == (1, n)
    assert np.allclose(got.numpy()[0], expected, atol=1e-5)


def test_tracking_batched_shapes():
    s = trajectory_tracking()
    x = torch.randn(7, 2)
    w = torch.randn(7, 2)
    out = s.step(x, w)
    assert out.shape == (7, 2)
    assert torch.allclose(out, x @ s.closed_loop.T + w, atol=1e-6)
    assert torch.allclose(s.predict(x), x @ s.closed_loop.T, atol=1e-6)


def test_user_systems():
    lin = linear_system("mine", [[0.5, 0.1], [0.0, 0.9]])
    assert torch.allclose(lin.step(torch.ones(1, 2), torch.zeros(1, 2)), torch.tensor([[0.6, 0.9]]))
    with pytest.warns(UserWarning, match="not asymptotically stable"):
        rw = linear_system("rw", [[1.0]])  # a random walk: allowed, clamped and counted
    assert rw.may_diverge and rw.dim == 1
    nl = nonlinear_system("sq", 1, lambda x, w: 0.5 * x ** 2 + w)
    assert nl.step(torch.tensor([[2.0]]), torch.tensor([[1.0]])).item() == 3.0
    with pytest.raises(ValueError, match="unknown system"):
        get_system("nope")


def test_systems_rebuild_from_their_spec_in_json():
    """Every named system, and user ones, round-trip through their JSON definition to the same dynamics."""
    import json

    from calm_viz.systems import SYSTEMS, SystemError_, system_from_spec
    x, w = torch.randn(5, 2), torch.randn(5, 2)
    for name in SYSTEMS:
        s = get_system(name)
        back = system_from_spec(json.loads(json.dumps(s.spec)))
        xs, ws = torch.randn(5, s.dim), torch.randn(5, s.dim)
        assert torch.equal(back.step(xs, ws), s.step(xs, ws)), name
        assert back.may_diverge == s.may_diverge and back.state_labels == s.state_labels
    vdp = system_from_spec({"kind": "nonlinear", "name": "v", "dim": 2, "function": "calm_viz.systems:van_der_pol_step",
                            "args": {"mu": 1.0}, "noise_gain": [[0.05, 0], [0, 0.05]]})
    assert not torch.equal(vdp.step(x, w), get_system("vdp").step(x, w))  # mu = 1, not 0.025
    for bad, field in (({"kind": "linear"}, "system.A"), ({"kind": "quadratic"}, "system.kind"),
                       ({"kind": "linear", "A": [[1, 2]]}, "square"), ({"kind": "linear", "A": [[0.5]], "Z": 1}, "unknown"),
                       ({"kind": "nonlinear", "dim": 2, "function": "os.path:nope"}, "not a trusted step function"),
                       ({"kind": "nonlinear", "dim": 3, "function": "calm_viz.systems:van_der_pol_step"}, "(3, 3) batch"),
                       ({"kind": "linear", "A": [[float("nan")]]}, "finite")):
        with pytest.raises(SystemError_, match=re.escape(field)):
            system_from_spec(bad)
