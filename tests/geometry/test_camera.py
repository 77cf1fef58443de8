"""Cameras: projection with distortion against OpenCV and kornia, its Jacobian against autograd
and finite differences, the scale pyramid, and intri/extri.yml I/O."""
import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.calibration import distort_points

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.easymocap import read_easymocap, write_easymocap

DIST = [(-0.25, 0.08, 1e-3, -2e-3, 0.02), (0.1, -0.05, -1.5e-3, 1e-3, 0.0), (0.0, 0.0, 0.0, 0.0, 0.0)]


def _cameras(make_cameras, dtype=torch.float64) -> Cameras:
    cams = make_cameras(azimuths_deg=(90.0, -60.0, 10.0), distance=4.0, focal=900.0, dtype=torch.float64)
    cams.dist = torch.tensor(DIST, dtype=torch.float64)
    return cams.to(dtype=dtype)


def _points(V, N, seed=0, dtype=torch.float64):
    """World points around the subject's volume (in view of every camera)."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-0.8, -0.8, 0.0], dtype=torch.float64)
    hi = torch.tensor([0.8, 0.8, 1.9], dtype=torch.float64)
    return (lo + (hi - lo) * torch.rand(V, N, 3, generator=gen, dtype=torch.float64)).to(dtype)


def test_project_matches_cv2_project_points(make_cameras, dtype):
    cams = _cameras(make_cameras, dtype)
    pts = _points(3, 200, dtype=dtype)
    uv = cams.project(pts)
    assert uv.shape == (3, 200, 2) and uv.dtype == dtype
    c64 = cams.to(dtype=torch.float64)
    for v in range(3):
        rvec = cv2.Rodrigues(c64.R[v].numpy())[0]
        ref, _ = cv2.projectPoints(pts[v].double().numpy(), rvec, c64.T[v].numpy(), c64.K[v].numpy(),
                                   c64.dist[v].numpy())
        tol = 2e-3 if dtype == torch.float32 else 1e-7
        np.testing.assert_allclose(uv[v].double().numpy(), ref[:, 0], atol=tol, rtol=0)
    # distortion matters here: without it the points land elsewhere
    plain = Cameras(cams.names, cams.K, torch.zeros_like(cams.dist), cams.R, cams.T, cams.sizes)
    assert float((plain.project(pts[:1]) - uv[:1]).norm(dim=-1).mean()) > 1.0


def test_project_matches_kornia_distort_points(make_cameras, dtype):
    cams = _cameras(make_cameras, dtype)
    pts = _points(3, 100, seed=1, dtype=dtype)
    xc = (cams.R[:, None] @ pts[..., None])[..., 0] + cams.T[:, None]
    ideal = (cams.K[:, None] @ (xc / xc[..., 2:])[..., None])[..., :2, 0]          # pinhole pixels
    ref = distort_points(ideal, cams.K, cams.dist)
    tol = dict(atol=2e-3, rtol=0) if dtype == torch.float32 else dict(atol=1e-8, rtol=0)
    torch.testing.assert_close(cams.project(pts), ref, **tol)


def test_project_broadcasts_shared_points_and_batches(make_cameras):
    cams = _cameras(make_cameras)
    pts = _points(1, 7, seed=2)
    uv = cams.project(pts)
    assert uv.shape == (3, 7, 2)
    torch.testing.assert_close(uv, cams.project(pts.expand(3, -1, -1)))
    batch = _points(3, 7, seed=3)[None].expand(4, -1, -1, -1).clone()
    batch[2] = pts
    out = cams.project(batch)
    assert out.shape == (4, 3, 7, 2)
    torch.testing.assert_close(out[2], uv)
    with pytest.raises(ValueError):
        cams.project(torch.zeros(2, 7, 3))


def test_projection_jacobian_matches_autograd(make_cameras, dtype):
    cams = _cameras(make_cameras, dtype)
    pts = _points(3, 50, seed=4, dtype=dtype).requires_grad_(True)
    uv, J = cams.project_with_jacobian(pts)
    assert J.shape == (3, 50, 2, 3)
    # each uv[v, n] depends on pts[v, n] only, so one backward pass per image axis gives its row
    rows = [torch.autograd.grad(uv[..., i].sum(), pts, retain_graph=True)[0] for i in range(2)]
    ref = torch.stack(rows, -2)
    tol = dict(atol=1e-2, rtol=1e-4) if dtype == torch.float32 else dict(atol=1e-8, rtol=1e-10)
    torch.testing.assert_close(J, ref, **tol)


def test_projection_jacobian_matches_finite_differences(make_cameras):
    cams = _cameras(make_cameras)
    pts = _points(3, 30, seed=5)
    _, J = cams.project_with_jacobian(pts)
    eps = 1e-6
    for k in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[k] = eps
        fd = (cams.project(pts + d) - cams.project(pts - d)) / (2 * eps)
        torch.testing.assert_close(J[..., k], fd, atol=1e-5, rtol=1e-6)


def test_scaled_maps_pixel_centres(make_cameras):
    cams = _cameras(make_cameras)
    pts = _points(3, 40, seed=6)
    half = cams.scaled(0.5)
    torch.testing.assert_close(half.project(pts), (cams.project(pts) + 0.5) * 0.5 - 0.5)
    assert half.sizes.tolist() == [[240, 320]] * 3
    torch.testing.assert_close(cams.K, _cameras(make_cameras).K)     # the original is unchanged


def test_select_and_centers(make_cameras):
    cams = _cameras(make_cameras)
    sub = cams.select(["c2", "c0"])
    assert sub.names == ["c2", "c0"]
    torch.testing.assert_close(sub.R, cams.R[[2, 0]])
    # camera 0 sits at azimuth 90 deg, 4 m from the target (0, 0, 0.9), at height 1
    torch.testing.assert_close(cams.centers[0], torch.tensor([0.0, 4.0, 1.0], dtype=torch.float64))
    with pytest.raises(InputError, match="c9"):
        cams.select(["c9"])


def test_save_load_round_trip(make_cameras, tmp_path):
    cams = _cameras(make_cameras)
    write_easymocap(cams, tmp_path / "intri.yml", tmp_path / "extri.yml")
    back = read_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml", dtype=torch.float64)
    assert back.names == cams.names
    for a, b in ((back.K, cams.K), (back.dist, cams.dist), (back.R, cams.R), (back.T, cams.T)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert back.sizes.tolist() == cams.sizes.tolist()
    text = (tmp_path / "extri.yml").read_text()
    assert "R_c0" in text and "Rot_c0" in text
    assert read_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml").K.dtype == torch.float32


def _write(path, names, mats):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for n in names:
        fs.write("", n)
    fs.endWriteStruct()
    for k, m in mats.items():
        fs.write(k, np.asarray(m, dtype=np.float64))
    fs.release()


@pytest.mark.parametrize("rotation", ["Rot_", "R_"])
def test_load_variants(make_cameras, tmp_path, rotation):
    """Only ``Rot_`` or only ``R_`` in extri.yml; ``D_`` (4 coefficients) instead of ``dist_``;
    no H_/W_ (sizes from the caller)."""
    cams = _cameras(make_cameras)
    names = cams.names
    intri = {f"K_{n}": cams.K[i].numpy() for i, n in enumerate(names)}
    intri.update({f"D_{n}": cams.dist[i, :4].numpy().reshape(1, 4) for i, n in enumerate(names)})
    extri = {f"T_{n}": cams.T[i].numpy().reshape(3, 1) for i, n in enumerate(names)}
    for i, n in enumerate(names):
        R = cams.R[i].numpy()
        extri[f"{rotation}{n}"] = R if rotation == "Rot_" else cv2.Rodrigues(R)[0]
    _write(tmp_path / "intri.yml", names, intri)
    _write(tmp_path / "extri.yml", names, extri)
    back = read_easymocap(tmp_path / "intri.yml", tmp_path / "extri.yml", image_sizes={"c1": (100, 200)},
                        dtype=torch.float64)
    torch.testing.assert_close(back.R, cams.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(back.dist[:, :4], cams.dist[:, :4], atol=1e-15, rtol=0)
    assert back.dist[:, 4].abs().max() == 0
    assert back.sizes.tolist() == [[0, 0], [100, 200], [0, 0]]


def test_load_errors_name_the_file(make_cameras, tmp_path):
    cams = _cameras(make_cameras)
    write_easymocap(cams, tmp_path / "intri.yml", tmp_path / "extri.yml")
    missing = tmp_path / "nowhere" / "extri.yml"
    with pytest.raises(InputError, match="nowhere"):
        read_easymocap(tmp_path / "intri.yml", missing)
    _write(tmp_path / "bad.yml", ["c0"], {"dist_c0": np.zeros((1, 5))})   # no K_c0
    with pytest.raises(InputError, match=r"bad\.yml.*K_c0"):
        read_easymocap(tmp_path / "bad.yml", tmp_path / "extri.yml")
    (tmp_path / "garbage.yml").write_text("this is : not [ yaml")
    with pytest.raises(InputError, match="garbage"):
        read_easymocap(tmp_path / "garbage.yml", tmp_path / "extri.yml")
