"""The visual-hull calibration check (``torchtrack calib check``): it passes a consistent rig
(also one given as OpenCV XML in millimetres with a z-down floor frame) and names a camera
whose orientation is off by 3 degrees."""
import math
import shutil

import cv2
import numpy as np
import pytest
import torch

from torchtrack.commands.cli import main
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.hull import check_calibration
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.opencv_xml import write_camera_files
from torchtrack.io.sequence import Sequence
from torchtrack.io.world import up_rotation
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("hull"), frames=6, views=VIEWS, noise=1.0, seed=5)


def turned(cams: Cameras, view: str, axis: int, degrees: float = 3.0) -> Cameras:
    """The rig with one camera rotated about its own centre (a bumped camera)."""
    rvec = np.zeros(3)
    rvec[axis] = math.radians(degrees)
    i = cams.names.index(view)
    R, T = cams.R.clone(), cams.T.clone()
    R[i] = torch.tensor(cv2.Rodrigues(rvec)[0], dtype=R.dtype) @ R[i]
    T[i] = -(R[i] @ cams.centers[i])
    return Cameras(list(cams.names), cams.K, cams.dist, R, T, cams.sizes)


def test_consistent_rig_passes(seq_dir):
    result = check_calibration(Sequence.open(seq_dir), frames=2)
    assert result.passed and result.culprit is None
    assert (result.agreement > 0.97).all(), result.table()


@pytest.mark.parametrize("view, axis", [("vr05", 0), ("vr07", 1), ("vr13", 0)])
def test_names_a_camera_turned_by_3_degrees(seq_dir, view, axis):
    seq = Sequence.open(seq_dir)
    seq.cameras = turned(seq.cameras, view, axis)
    result = check_calibration(seq, frames=2)
    assert result.culprit == view and not result.passed, result.table()


def test_cli_exit_codes(seq_dir, tmp_path, capsys):
    assert main(["calib", "check", str(seq_dir), "--frames", "2", "--quiet"]) == 0
    assert "consistent" in capsys.readouterr().out
    bad = tmp_path / "bad"
    shutil.copytree(seq_dir / "masks", bad / "masks")
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    write_easymocap(turned(seq.cameras, "vr05", 1), bad / "intri.yml", bad / "extri.yml")
    assert main(["calib", "check", str(bad), "--frames", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera vr05 disagrees" in err[0]


def test_opencv_xml_in_mm_with_a_z_down_floor_frame(seq_dir, tmp_path):
    """The held-back recording's case: one XML per camera, millimetres, z pointing into the floor."""
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    W = torch.tensor(up_rotation("-z"), dtype=torch.float64)
    zdown = Cameras(seq.views, seq.cameras.K, seq.cameras.dist, seq.cameras.R @ W, seq.cameras.T, seq.cameras.sizes)
    assert float(zdown.centers[:, 2].max()) < 0                              # cameras 'below' z = 0
    rec = tmp_path / "rec"
    shutil.copytree(seq_dir / "masks", rec / "masks")
    write_camera_files(zdown, rec / "calib", scale=1000.0)
    for f in (rec / "calib").iterdir():                                      # as such files come: no size
        f.write_text("\n".join(line for line in f.read_text().splitlines() if "image_" not in line))
    back = Sequence.open(rec, dtype=torch.float64)
    torch.testing.assert_close(back.cameras.R, seq.cameras.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(back.cameras.T, seq.cameras.T, atol=1e-9, rtol=0)
    assert back.cameras.sizes.tolist() == seq.cameras.sizes.tolist()          # from the masks
    assert check_calibration(back, frames=2).passed


def test_views_of_two_image_sizes(seq_dir, tmp_path):   # issue 26 cause #14 (masks of two sizes)
    """One view's masks padded right and bottom (a camera with a larger sensor), its size in
    intri.yml: the check passes as before, and a turned camera is still named."""
    padded = tmp_path / "padded"
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    for v in VIEWS:
        (padded / "masks" / v).mkdir(parents=True)
        for f in range(seq.num_frames):
            m = seq.mask(f, v) * np.uint8(255)
            if v == "vr05":
                m = np.pad(m, ((0, 48), (0, 32)))
            cv2.imwrite(str(padded / "masks" / v / f"{f:06d}.png"), m)
    cams = seq.cameras
    cams.sizes[VIEWS.index("vr05")] += torch.tensor([48, 32])
    write_easymocap(cams, padded / "intri.yml", padded / "extri.yml")
    result = check_calibration(Sequence.open(padded), frames=2)
    assert result.passed and (result.agreement > 0.97).all(), result.table()
    turned_seq = Sequence.open(padded)
    turned_seq.cameras = turned(turned_seq.cameras, "vr07", 1)
    assert check_calibration(turned_seq, frames=2).culprit == "vr07"
