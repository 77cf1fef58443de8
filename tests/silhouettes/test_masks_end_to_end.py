"""Done-when of issue 10: a synthetic sequence rendered as colour videos (textured background,
lighting flicker, sensor noise, foot shadows, MJPG) -> ``torchtrack masks`` -> ``track``: the
ankle error is within 2 px of tracking the true masks; the masks' E_S against the truth is
reported (and bounded), also with the white balance drifting. The recording's calibration is
given as the held-back recording's is: one OpenCV XML per camera, millimetres, a z-down floor
frame, no image size; the rig passes ``calib check``."""
import shutil

import cv2
import pytest
import torch

from torchtrack.commands.cli import main
from torchtrack.geometry.camera import Cameras
from torchtrack.io.opencv_xml import write_camera_files
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.io.world import up_rotation
from torchtrack.metrics import evaluate, mask_errors
from torchtrack.synth.recording import write_recording
from torchtrack.synth.synthesize import synthesize


@pytest.mark.slow
def test_video_to_masks_to_track(tmp_path):
    true_dir = synthesize(tmp_path / "true", frames=8, views=["vr03", "vr05", "vr13"], noise=0, seed=3)
    rec = write_recording(true_dir, tmp_path / "rec", seed=3)
    (rec / "calib.toml").unlink()
    rig = Sequence.open(true_dir, dtype=torch.float64).cameras
    zdown = Cameras(rig.names, rig.K, rig.dist, rig.R @ torch.tensor(up_rotation("-z")), rig.T, rig.sizes)
    for f in write_camera_files(zdown, rec / "calib", scale=1000.0):
        f.write_text("\n".join(line for line in f.read_text().splitlines() if "image_" not in line))
    assert main(["masks", str(rec), "--out", str(tmp_path / "seq"), "--quiet"]) == 0
    assert main(["calib", "check", str(tmp_path / "seq"), "--frames", "2", "--quiet"]) == 0
    shutil.copy(true_dir / "groundtruth.json", tmp_path / "seq")
    truth, found = Sequence.open(true_dir), Sequence.open(tmp_path / "seq")
    es = mask_errors(truth, found).numpy()
    print(f"\nmasks E_S against the true masks: mean {100 * es.mean():.2f} %, worst frame {100 * es.max():.2f} %")
    assert es.mean() < 0.08 and es.max() < 0.12
    ankle = {}
    for name, seq in [("true", truth), ("video", found)]:
        out = tmp_path / f"track_{name}"
        assert main(["track", str(seq.path), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 0
        ankle[name] = evaluate(seq, read_track(out))["ankle_px_mean"]
    print(f"ankle error: true masks {ankle['true']:.2f} px, masks from video {ankle['video']:.2f} px")
    assert abs(ankle["video"] - ankle["true"]) <= 2.0


@pytest.mark.slow
def test_a_plate_with_a_person_and_a_bystander_in_one_view(tmp_path):
    """The plates show another person who has left (every view); one view's recording has a
    figure larger than the subject that no other camera sees: the masks hold the subject alone,
    as with a clean scene, where one view alone would keep the larger figure."""
    views = ["vr03", "vr05", "vr13"]
    true_dir = synthesize(tmp_path / "true", frames=8, views=views, noise=0, seed=3)
    rec = write_recording(true_dir, tmp_path / "rec", seed=3, plate_person=(1.5, -1.0), bystander="vr05")
    truth = Sequence.open(true_dir)
    es = {}
    for keep in ("subject", "largest"):
        assert main(["masks", str(rec), "--out", str(tmp_path / keep), "--keep", keep, "--quiet"]) == 0
        es[keep] = mask_errors(truth, Sequence.open(tmp_path / keep)).numpy().mean(0)   # (V,)
    assert (es["subject"] < 0.10).all() and es["subject"].mean() < 0.07, es["subject"]
    assert es["largest"][1] > 1.0                          # the view alone takes the bystander
    subject = Sequence.open(tmp_path / "subject")
    H, W = subject.mask(0, "vr05").shape
    assert all(subject.mask(f, "vr05")[H // 3:, : W // 10].sum() == 0 for f in range(8))   # where it walks


@pytest.mark.slow
def test_a_recording_whose_white_balance_drifts(tmp_path):
    """Red and blue drift 15 % apart over the recording (auto white balance), the plates as
    taken: the colour balance is matched per channel, and the masks stay as a clean scene's."""
    views = ["vr03", "vr05", "vr13"]
    true_dir = synthesize(tmp_path / "true", frames=8, views=views, noise=0, seed=4)
    rec = write_recording(true_dir, tmp_path / "rec", seed=4, white_balance=0.15)
    cap = cv2.VideoCapture(str(rec / "videos" / "vr03.avi"))
    first, *_, last = [cap.read()[1].reshape(-1, 3).mean(0) for _ in range(8)]
    assert last[0] / last[2] > 1.25 * first[0] / first[2]          # blue over red, BGR: the drift is there
    assert main(["masks", str(rec), "--out", str(tmp_path / "seq"), "--quiet"]) == 0
    es = mask_errors(Sequence.open(true_dir), Sequence.open(tmp_path / "seq")).numpy()
    assert es.mean() < 0.08, es.mean(0)
