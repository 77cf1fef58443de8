"""Twists: hat, the closed-form exponential against the matrix exponential, the adjoint."""
import torch

from torchtrack.body.twists import adjoint_apply, hat, prismatic_twist, revolute_twist, twist_exp, twist_hat


def _tol(dtype):
    return dict(atol=1e-5, rtol=1e-5) if dtype == torch.float32 else dict(atol=1e-11, rtol=1e-11)


def _random_twists(n, dtype, gen):
    """n revolute twists (unit axis through a random point) and n prismatic twists."""
    axis = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    point = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    direction = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    xi = torch.cat([revolute_twist(axis, point), prismatic_twist(direction)])
    return xi.to(dtype), axis.to(dtype), point.to(dtype)


def test_hat_is_cross_product(dtype):
    gen = torch.Generator().manual_seed(0)
    w, x = torch.randn(2, 10, 3, generator=gen).to(dtype)
    torch.testing.assert_close((hat(w) @ x[..., None])[..., 0], torch.cross(w, x, dim=-1), **_tol(dtype))


def test_twist_exp_matches_matrix_exp(dtype):
    gen = torch.Generator().manual_seed(1)
    xi, _, _ = _random_twists(16, dtype, gen)
    theta = (4 * torch.rand(32, generator=gen, dtype=torch.float64) - 2).to(dtype)
    expected = torch.linalg.matrix_exp(twist_hat(xi) * theta[:, None, None])
    got = twist_exp(xi, theta)
    torch.testing.assert_close(got, expected, **_tol(dtype))
    # batched over leading dimensions too
    torch.testing.assert_close(twist_exp(xi.reshape(4, 8, 6), theta.reshape(4, 8)), expected.reshape(4, 8, 4, 4))


def test_revolute_exp_fixes_its_axis_and_prismatic_translates(dtype):
    gen = torch.Generator().manual_seed(2)
    xi, axis, point = _random_twists(8, dtype, gen)
    g = twist_exp(xi[:8], torch.full((8,), 0.7, dtype=dtype))
    on_axis = point + 0.3 * axis
    moved = (g[:, :3, :3] @ on_axis[..., None])[..., 0] + g[:, :3, 3]
    torch.testing.assert_close(moved, on_axis, **_tol(dtype))
    gp = twist_exp(xi[8:], torch.full((8,), 0.7, dtype=dtype))
    torch.testing.assert_close(gp[:, :3, :3], torch.eye(3, dtype=dtype).expand(8, 3, 3))
    torch.testing.assert_close(gp[:, :3, 3], 0.7 * xi[8:, :3], **_tol(dtype))


def test_adjoint_conjugates_the_twist(dtype):
    gen = torch.Generator().manual_seed(3)
    xi, _, _ = _random_twists(8, dtype, gen)
    other, _, _ = _random_twists(8, dtype, gen)
    g = twist_exp(other, torch.rand(16, generator=gen, dtype=torch.float64).to(dtype) * 3) \
        @ twist_exp(other.flip(0), torch.rand(16, generator=gen, dtype=torch.float64).to(dtype))
    ad = adjoint_apply(g, xi)
    # hat(Ad(g) xi) = g hat(xi) g^-1 (paper eq. 8) ...
    torch.testing.assert_close(twist_hat(ad), g @ twist_hat(xi) @ torch.linalg.inv(g), **_tol(dtype))
    # ... hence exp(Ad(g) xi theta) = g exp(xi theta) g^-1
    theta = torch.full((16,), 0.9, dtype=dtype)
    torch.testing.assert_close(twist_exp(ad, theta), g @ twist_exp(xi, theta) @ torch.linalg.inv(g),
                               **_tol(dtype))


def test_twist_exp_of_screw_motions_matches_matrix_exp(dtype):
    """Unit axis with a pitch (w . v != 0): the closed form's w w^T v theta term, which the body's
    pure rotations never exercise."""
    gen = torch.Generator().manual_seed(3)
    w = torch.randn(2, 5, 3, generator=gen, dtype=torch.float64)
    w = w / w.norm(dim=-1, keepdim=True)
    v = torch.randn(2, 5, 3, generator=gen, dtype=torch.float64)
    xi = torch.cat([v, w], -1).to(dtype)
    assert float((w * v).sum(-1).abs().min()) > 1e-3
    theta = (4 * torch.rand(2, 5, generator=gen, dtype=torch.float64) - 2).to(dtype)
    torch.testing.assert_close(twist_exp(xi, theta), torch.linalg.matrix_exp(twist_hat(xi) * theta[..., None, None]),
                               **_tol(dtype))
