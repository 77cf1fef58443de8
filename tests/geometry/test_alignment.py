"""Aligning a calibration's views with their silhouettes (``geometry.alignment``): a view whose
principal point is off by tens of pixels is found and moved back, a consistent rig is left
alone, and ``calib check --align`` / ``masks`` write the aligned calibration beside the given one."""
import shutil

import cv2
import numpy as np
import pytest
import torch

from torchtrack.commands.cli import _align, main
from torchtrack.geometry.alignment import Alignment, align_sequence
from torchtrack.geometry.camera import Cameras
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.sequence import Sequence
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("align"), frames=6, views=VIEWS, noise=1.0, seed=3)


def shifted(cams: Cameras, view: str, dx: float, dy: float) -> Cameras:
    """The rig with one view's principal point moved by (dx, dy) pixels."""
    K = cams.K.clone()
    K[cams.names.index(view), 0, 2] += dx
    K[cams.names.index(view), 1, 2] += dy
    return Cameras(list(cams.names), K, cams.dist, cams.R, cams.T, cams.sizes)


def test_consistent_rig_is_left_alone(seq_dir):
    a = align_sequence(Sequence.open(seq_dir, dtype=torch.float64))
    assert not a.worth_it, (a.offsets, a.before, a.after)
    assert np.abs(a.offsets).max() <= 3.0


@pytest.mark.parametrize("view, dx, dy", [("vr05", 18.0, -11.0), ("vr13", -25.0, 6.0)])
def test_a_shifted_view_is_moved_back(seq_dir, view, dx, dy):
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    seq.cameras = shifted(seq.cameras, view, dx, dy)
    a = align_sequence(seq)
    assert a.worth_it and a.after.mean() > a.before.mean() + 0.02
    k = a.views.index(view)
    assert np.allclose(a.offsets[k], [-dx, -dy], atol=3.0), a.offsets
    assert np.abs(np.delete(a.offsets, k, 0)).max() <= 3.0, a.offsets      # the person kept in place
    assert view in a.moved()


def test_apply_moves_principal_points_only(seq_dir):
    cams = Sequence.open(seq_dir, dtype=torch.float64).cameras
    a = Alignment(list(cams.names), np.array([[1.0, 2.0], [0, 0], [-3.0, 0.5], [0, 0]]), np.zeros(4), np.zeros(4))
    moved = a.apply(cams)
    assert torch.allclose(moved.K[:, 0, 2] - cams.K[:, 0, 2], torch.tensor([1.0, 0, -3.0, 0], dtype=torch.float64))
    assert torch.allclose(moved.K[:, 1, 2] - cams.K[:, 1, 2], torch.tensor([2.0, 0, 0.5, 0], dtype=torch.float64))
    assert torch.equal(moved.R, cams.R) and torch.equal(moved.T, cams.T)
    assert torch.equal(moved.K[:, 0, 0], cams.K[:, 0, 0])


def test_calib_check_align_writes_and_keeps_the_given(seq_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(seq_dir / "masks", bad / "masks")
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    write_easymocap(shifted(seq.cameras, "vr07", 20.0, 15.0), bad / "intri.yml", bad / "extri.yml")
    given = (bad / "intri.yml").read_text()
    assert main(["calib", "check", str(bad), "--frames", "2", "--align", "--quiet"]) == 0
    assert (bad / "intri.given.yml").read_text() == given
    fixed = Sequence.open(bad, dtype=torch.float64).cameras
    k = fixed.names.index("vr07")
    assert abs(float(fixed.K[k, 0, 2] - seq.cameras.K[k, 0, 2])) <= 3.0
    assert abs(float(fixed.K[k, 1, 2] - seq.cameras.K[k, 1, 2])) <= 3.0


def test_masks_without_the_person_leave_the_calibration(seq_dir, tmp_path, caplog):
    blank = tmp_path / "blank"
    shutil.copytree(seq_dir, blank)
    for view in ("vr05", "vr07", "vr13"):                # three views see no one: no hull anywhere
        for png in (blank / "masks" / view).glob("*.png"):
            cv2.imwrite(str(png), np.zeros_like(cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)))
    given = (blank / "intri.yml").read_text()
    _align(blank)
    assert (blank / "intri.yml").read_text() == given and not (blank / "intri.given.yml").exists()
    assert "not aligned" in caplog.text
