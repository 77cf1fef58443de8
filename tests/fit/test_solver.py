"""Batched damped Gauss-Newton step and joint-limit penalties (paper §4.3, §4.5)."""
import torch

from torchtrack.body.model import LUMBAR_DOFS
from torchtrack.fit.solver import LUMBAR_PRIOR, compute_delta, limit_penalty, normal_equations, pose_prior, with_prior
from torchtrack.fit.stages import solve_stages


def test_normal_equations_match_weighted_least_squares(dtype):
    g = torch.Generator().manual_seed(0)
    J = torch.randn(3, 50, 4, generator=g, dtype=dtype)
    d = torch.randn(3, 50, generator=g, dtype=dtype)
    w = torch.rand(3, 50, generator=g, dtype=dtype)
    H, b = normal_equations(J, d, w)
    delta = compute_delta(H, b, damping=0.0, ridge=0.0)
    for i in range(3):
        sw = w[i].sqrt()[:, None]
        ref = torch.linalg.lstsq(J[i] * sw, d[i, :, None] * sw).solution[:, 0]
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        assert torch.allclose(delta[i], ref, atol=tol, rtol=tol)


def test_no_data_gives_zero_step_never_nan():
    H = torch.zeros(2, 7, 7)
    g = torch.zeros(2, 7)
    delta = compute_delta(H, g)
    assert (delta == 0).all()


def test_indefinite_system_falls_back_without_nan():
    H = torch.stack([-torch.eye(3), torch.eye(3) * 2])
    g = torch.ones(2, 3)
    delta = compute_delta(H, g)
    assert torch.isfinite(delta).all()
    assert torch.allclose(delta[1], g[1] / (2 * 1.01), atol=1e-5)     # the good one is solved normally


def test_limit_penalty_pulls_back_only_violations():
    theta = torch.tensor([[0.5, -0.2, 3.0]], dtype=torch.float64)
    lower = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    upper = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
    H = torch.eye(3, dtype=torch.float64)[None] * 4
    mu, gp = limit_penalty(theta, lower, upper, H, stiffness=10.0)
    assert mu[0, 0] == 0 and mu[0, 1] > 0 and mu[0, 2] > 0
    step = compute_delta(H + torch.diag_embed(mu), gp, damping=0.0, ridge=0.0)
    assert step[0, 0] == 0
    assert 0 < float(step[0, 1]) <= 0.2 and -1.0 <= float(step[0, 2]) < 0   # towards the limits, not past
    # stiffer penalties get closer to the limit
    mu2, gp2 = limit_penalty(theta, lower, upper, H, stiffness=1000.0)
    step2 = compute_delta(H + torch.diag_embed(mu2), gp2, damping=0.0, ridge=0.0)
    assert float(step2[0, 1]) > float(step[0, 1])


def test_limit_penalty_is_the_stiffness_times_the_data_curvature():
    """mu_k = stiffness (H_kk + 1) on violated angles (so it binds at any image scale) and the
    gradient term -mu_k * violation_k; exactly at a limit there is nothing to pull back."""
    theta = torch.tensor([[1.5, -0.25, 1.0, 0.0]], dtype=torch.float64)
    lower = torch.zeros(4, dtype=torch.float64)
    upper = torch.ones(4, dtype=torch.float64)
    H = torch.diag(torch.tensor([3.0, 7.0, 2.0, 5.0], dtype=torch.float64))[None]
    mu, gp = limit_penalty(theta, lower, upper, H, stiffness=10.0)
    torch.testing.assert_close(mu[0], torch.tensor([40.0, 80.0, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(gp[0], torch.tensor([-20.0, 20.0, 0.0, 0.0], dtype=torch.float64))


def test_a_failed_factorization_is_retried_with_100x_the_damping():
    """H indefinite at damping 0.01 but positive definite at 1: that hypothesis gets the solution
    of the retry, the other one its first solution."""
    bad = torch.tensor([[1.0, 1.02], [1.02, 1.0]], dtype=torch.float64)
    good = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    H, g = torch.stack([bad, good]), torch.tensor([[1.0, -2.0], [0.5, 1.0]], dtype=torch.float64)
    delta = compute_delta(H, g, damping=0.01, ridge=0.0)
    for b, lam in ((0, 1.0), (1, 0.01)):
        A = H[b] + lam * torch.diag(torch.diagonal(H[b]))
        torch.testing.assert_close(delta[b], torch.linalg.solve(A, g[b]), rtol=1e-12, atol=1e-12)


def test_non_finite_data_gives_a_zero_step():
    H = torch.eye(3, dtype=torch.float64).expand(3, 3, 3).clone()
    g = torch.tensor([[float("nan"), 1.0, 1.0], [float("inf"), 1.0, 1.0], [-float("inf"), 1.0, 1.0]],
                     dtype=torch.float64)
    delta = compute_delta(H, g, damping=0.0, ridge=0.0)
    assert torch.isfinite(delta).all()
    assert (delta[:, 0] == 0).all()


def test_the_pose_prior_pulls_only_the_lumbar_angles_towards_0():
    """With the data asking for the same step on every DOF (decoupled, H = h I), the lumbar
    angles' step falls short of it by what the prior pulls towards 0: the minimum of
    h (D - 1)^2 + p (theta + D)^2 with p = LUMBAR_PRIOR (h + 1); the other DOFs take it fully."""
    dofs = ("tx", "ry", LUMBAR_DOFS[0], "l_hip_flex", LUMBAR_DOFS[2])
    prior = pose_prior(dofs, torch.float64)
    assert prior.tolist() == [0.0, 0.0, LUMBAR_PRIOR, 0.0, LUMBAR_PRIOR]
    assert pose_prior(("tx", "l_hip_flex")) is None                    # nothing to pull: no work
    h, D = 50.0, len(dofs)
    F = torch.zeros(1, 1, D + 1, D + 1, dtype=torch.float64)
    F[0, 0, :D, :D] = h * torch.eye(D, dtype=torch.float64)
    F[0, 0, :D, D] = h                                                  # g = h: the data's step is 1
    theta = torch.full((1, D), 0.3, dtype=torch.float64)
    inf = torch.full((D,), float("inf"), dtype=torch.float64)
    columns = [torch.arange(D)]
    delta = solve_stages(F, theta, -inf, inf, columns, 10.0, 0.0, prior)
    p = LUMBAR_PRIOR * (h + 1)
    expected = torch.tensor([1.0, 1.0, (h - p * 0.3) / (h + p), 1.0, (h - p * 0.3) / (h + p)], dtype=torch.float64)
    torch.testing.assert_close(delta[0], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(solve_stages(F, theta, -inf, inf, columns, 10.0, 0.0), torch.ones(1, D,
                               dtype=torch.float64), atol=1e-6, rtol=0)


def test_the_prior_pulls_each_hypothesis_towards_its_own_target():
    """``with_prior`` with a target per hypothesis (the carried hypotheses' starts): the step on a
    pulled DOF is the minimum of h (D - 1)^2 + p (theta + D - target)^2, so a hypothesis whose
    target is where the data's step ends takes the full step and one whose target is behind it
    falls short; the unpulled DOF takes the data's step in both."""
    h, D = 50.0, 2
    F = torch.zeros(2, 1, D + 1, D + 1, dtype=torch.float64)
    F[:, 0, :D, :D] = h * torch.eye(D, dtype=torch.float64)
    F[:, 0, :D, D] = h                                                  # the data's step is 1 on both DOFs
    theta = torch.full((2, D), 0.3, dtype=torch.float64)
    target = torch.tensor([[1.3, 1.3], [0.3, 0.3]], dtype=torch.float64)
    weights = torch.tensor([0.2, 0.0], dtype=torch.float64)
    inf = torch.full((D,), float("inf"), dtype=torch.float64)
    delta = solve_stages(with_prior(F, theta, weights, target), theta, -inf, inf, [torch.arange(D)], 10.0, 0.0)
    p = 0.2 * (h + 1)
    expected = torch.tensor([[1.0, 1.0], [h / (h + p), 1.0]], dtype=torch.float64)
    torch.testing.assert_close(delta, expected, atol=1e-6, rtol=0)
