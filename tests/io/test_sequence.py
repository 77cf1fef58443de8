"""Opening sequences: the native layout, the CMU MoBo layout, input errors, dev_walk1."""
import json

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.model import JOINT_NAMES
from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.sequence import Sequence

H, W = 12, 16


def _cams(names, make_cameras, size=(H, W)) -> Cameras:
    cams = make_cameras(azimuths_deg=(90.0, 0.0, -90.0)[:len(names)], size=size, focal=20.0)
    cams.names = list(names)
    return cams


def _mask(view: int, frame: int) -> np.ndarray:
    """A distinct small rectangle per view and frame (0/255)."""
    m = np.zeros((H, W), np.uint8)
    m[2 + frame:6 + frame, 3 + 2 * view:7 + 3 * view] = 255
    return m


def _native(tmp_path, make_cameras, views=("a", "b"), frames=3, suffix=".png"):
    seq = tmp_path / "seq"
    for v, name in enumerate(views):
        (seq / "masks" / name).mkdir(parents=True)
        for f in range(frames):
            cv2.imwrite(str(seq / "masks" / name / f"{f:06d}{suffix}"), _mask(v, f))
    write_easymocap(_cams(views, make_cameras), seq / "intri.yml", seq / "extri.yml")
    return seq


def test_native_sequence(tmp_path, make_cameras):
    path = _native(tmp_path, make_cameras)
    (path / "masks" / "a" / "notes.txt").write_text("not a mask")          # ignored
    seq = Sequence.open(path)
    assert seq.layout == "native" and seq.name == "seq"
    assert seq.views == ["a", "b"] and seq.num_frames == 3
    assert seq.groundtruth is None
    assert seq.cameras.sizes.tolist() == [[H, W], [H, W]]
    for f in range(3):
        masks = seq.masks(f)
        assert masks.shape == (2, H, W) and masks.dtype == torch.uint8
        for v in range(2):
            np.testing.assert_array_equal(masks[v].numpy(), (_mask(v, f) > 127).astype(np.uint8))
    np.testing.assert_array_equal(seq.masks(1, ["b"])[0].numpy(), _mask(1, 1) // 255)
    assert seq.parse_views(None) == ["a", "b"] and seq.parse_views("b") == ["b"]
    with pytest.raises(InputError, match="zz"):
        seq.parse_views("a,zz")


def test_native_groundtruth(tmp_path, make_cameras):
    path = _native(tmp_path, make_cameras)
    order = list(reversed(JOINT_NAMES))                                    # any order in the file
    rows = [[[f, j, 0.5] for j in range(len(order))] for f in range(3)]
    rows[2][0] = None                                                      # r_wrist unknown in frame 2
    (path / "groundtruth.json").write_text(json.dumps({"fps": 25, "joint_names": order, "joints3d": rows}))
    seq = Sequence.open(path, dtype=torch.float64)
    gt = seq.groundtruth
    assert gt.shape == (3, 17, 3) and seq.fps == 25
    pelvis = order.index("pelvis")
    torch.testing.assert_close(gt[1, JOINT_NAMES.index("pelvis")], torch.tensor([1.0, pelvis, 0.5],
                                                                               dtype=torch.float64))
    assert bool(gt[2, JOINT_NAMES.index("r_wrist")].isnan().all())
    assert int(gt.isnan().any(-1).sum()) == 1
    (path / "groundtruth.json").write_text(json.dumps({"joint_names": order, "joints3d": rows[:2]}))
    with pytest.raises(InputError, match="groundtruth.json"):
        Sequence.open(path)


def _mobo(tmp_path, make_cameras, inverted=("vr13",)):
    root = tmp_path / "mobo"
    cond = root / "moboBgSub" / "04002" / "slowWalk"
    for v, name in enumerate(("vr03", "vr13")):
        d = cond / f"{name}_7"
        d.mkdir(parents=True)
        for f in range(4):
            m = _mask(v, f % 3)
            cv2.imwrite(str(d / f"sil1{f + 1:04d}.pbm"), 255 - m if name in inverted else m)
    # calibration two folders up from the condition folder, without image sizes
    cams = _cams(["vr03", "vr13", "vr05"], make_cameras)
    write_easymocap(cams, root / "moboBgSub" / "intri.yml", root / "moboBgSub" / "extri.yml")
    for key in ("H_", "W_"):
        text = (root / "moboBgSub" / "intri.yml").read_text()
        (root / "moboBgSub" / "intri.yml").write_text(
            "\n".join(line for line in text.splitlines() if not line.startswith(key)) + "\n")
    return cond


def test_mobo_layout_with_inverted_polarity(tmp_path, make_cameras, caplog):
    cond = _mobo(tmp_path, make_cameras)
    assert (cond / "vr03_7" / "sil10001.pbm").is_file()
    seq = Sequence.open(cond)
    assert seq.layout == "mobo"
    assert seq.views == ["vr03", "vr13"]                                  # vr05 has no masks
    assert seq.num_frames == 4
    assert seq.cameras.sizes.tolist() == [[H, W], [H, W]]                 # from the images
    with caplog.at_level("WARNING"):
        for f in range(4):
            for v, name in enumerate(seq.views):
                np.testing.assert_array_equal(seq.mask(f, name), _mask(v, f % 3) // 255)
    assert "vr13" in caplog.text and "vr03" not in caplog.text            # the flip is reported


def test_mobo_without_calibration(tmp_path):
    cond = tmp_path / "moboBgSub" / "04002" / "fastWalk"
    (cond / "vr03_7").mkdir(parents=True)
    cv2.imwrite(str(cond / "vr03_7" / "sil10001.pbm"), _mask(0, 0))
    with pytest.raises(InputError, match="intri.yml"):
        Sequence.open(cond)


def test_missing_masks_folder(tmp_path, make_cameras):
    path = tmp_path / "empty_seq"
    path.mkdir()
    write_easymocap(_cams(["a"], make_cameras), path / "intri.yml", path / "extri.yml")
    with pytest.raises(InputError, match="empty_seq"):
        Sequence.open(path)
    with pytest.raises(InputError, match="nothing_here"):
        Sequence.open(tmp_path / "nothing_here")


def test_different_frame_counts(tmp_path, make_cameras):
    path = _native(tmp_path, make_cameras)
    (path / "masks" / "b" / "000002.png").unlink()
    with pytest.raises(InputError, match=r"seq.*a=3.*b=2"):
        Sequence.open(path)


def test_mask_size_mismatch(tmp_path, make_cameras):
    path = _native(tmp_path, make_cameras)
    # calibration H_/W_ disagree with the masks: caught on open, naming intri.yml
    write_easymocap(_cams(["a", "b"], make_cameras, size=(H + 1, W)), path / "intri.yml", path / "extri.yml")
    with pytest.raises(InputError, match="intri.yml"):
        Sequence.open(path)
    # one frame of another size: caught when that frame is read, naming the file
    write_easymocap(_cams(["a", "b"], make_cameras), path / "intri.yml", path / "extri.yml")
    cv2.imwrite(str(path / "masks" / "b" / "000001.png"), np.zeros((H, W + 2), np.uint8))
    seq = Sequence.open(path)
    seq.masks(0)
    with pytest.raises(InputError, match=r"b[/\\]000001\.png"):
        seq.masks(1)


def test_unreadable_mask(tmp_path, make_cameras):
    path = _native(tmp_path, make_cameras)
    (path / "masks" / "a" / "000002.png").write_bytes(b"not an image")
    seq = Sequence.open(path)
    with pytest.raises(InputError, match="000002.png"):
        seq.mask(2, "a")


def test_dev_walk1(dev_seq):
    assert dev_seq.views == ["vr03", "vr05", "vr07", "vr13", "vr16", "vr17"]
    assert dev_seq.num_frames == 340
    assert dev_seq.groundtruth.shape == (340, 17, 3)
    assert bool(torch.isfinite(dev_seq.groundtruth[0]).all())
    masks = dev_seq.masks(0)
    assert masks.shape == (6, 486, 640)
    assert set(masks.unique().tolist()) == {0, 1}
    assert 0.005 < float(masks.float().mean()) < 0.3          # the person is the minority class
    assert dev_seq.default_views() == ["vr03", "vr05", "vr07", "vr13"]


def test_stream_reads_ahead_in_order(tmp_path):
    from torchtrack.synth.synthesize import synthesize
    seq = Sequence.open(synthesize(tmp_path / "s", frames=7, views=["vr03", "vr13"], noise=0.0))
    frames = [5, 0, 3, 6, 1]
    got = list(seq.stream(frames, ["vr13"], ahead=2))
    assert len(got) == len(frames)
    for f, m in zip(frames, got):
        assert torch.equal(m, seq.masks(f, ["vr13"]))


def test_a_view_named_twice_is_refused(tmp_path, make_cameras):       # issue 26 cause #9
    """--views vr03,vr03,vr05 would make two cameras count as three (and choose the DOF set of
    three views): one line naming the view."""
    seq = Sequence.open(_native(tmp_path, make_cameras))
    assert seq.parse_views("a,b") == ["a", "b"]
    with pytest.raises(InputError, match="a named more than once"):
        seq.parse_views("a,a,b")


@pytest.mark.parametrize("saved", ["0/1", "16-bit", "16-bit 0/1", "colour", "16-bit 0/255"])
def test_masks_as_users_save_them(tmp_path, make_cameras, saved):     # issue 26 cause #2
    """Masks saved as 0/1, as 16-bit PNGs (0/65535, 0/1, 0/255) or in colour read as the 0/255
    grey masks do (before, 0/1 masks read as empty: E_S of millions of percent)."""
    reference = Sequence.open(_native(tmp_path / "ref", make_cameras))
    path = _native(tmp_path / "user", make_cameras)
    for file in sorted((path / "masks").rglob("*.png")):
        m = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
        out = {"0/1": (m > 127).astype(np.uint8), "16-bit": (m > 127).astype(np.uint16) * 65535,
               "16-bit 0/1": (m > 127).astype(np.uint16), "colour": cv2.cvtColor(m, cv2.COLOR_GRAY2BGR),
               "16-bit 0/255": m.astype(np.uint16)}[saved]
        cv2.imwrite(str(file), out)
    seq = Sequence.open(path)
    for f in range(seq.num_frames):
        assert torch.equal(seq.masks(f), reference.masks(f))
        assert int(seq.masks(f).sum()) > 0
