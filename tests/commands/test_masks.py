"""Silhouettes from video (torchtrack.commands.masks, ``torchtrack masks``): background models, flicker,
shadows, clean-up, the recording folder, frames kept in step, errors."""
import cv2
import numpy as np
import pytest

from torchtrack.checks import InputError
from torchtrack.commands.cli import main
from torchtrack.commands.masks import Frames, MaskOptions, Subtractor, clean_silhouette
from torchtrack.io.pose2sim import write_toml
from torchtrack.io.sequence import Sequence
from torchtrack.synth.synthesize import mobo_rig

H, W = 60, 80


def _scene(rng, gain=1.0, person=True, shadow=False):
    """A textured background, a 'person' rectangle with a head, an optional floor shadow."""
    yy, xx = np.mgrid[:H, :W]
    bg = np.stack([90 + 40 * np.sin(xx / 5.0), 120 + 30 * np.cos(yy / 4.0), 100 + 20 * np.sin((xx + yy) / 7.0)], -1)
    img = bg.copy()
    truth = np.zeros((H, W), np.uint8)
    if shadow:
        img[50:56, 45:70] *= 0.6                                               # darker, same colour
    if person:
        truth[15:50, 30:42] = 1
        cv2.circle(truth, (36, 9), 5, 1, -1)                                   # a head, apart from the body
        img[truth > 0] = (40, 200, 230)
    noisy = img * gain + rng.normal(0, 3, img.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8), truth


@pytest.mark.parametrize("method", ["median", "mog2", "knn"])
def test_subtraction_under_flicker_with_shadow(method):
    rng = np.random.default_rng(0)
    background = [_scene(rng, gain=g, person=False)[0] for g in (0.92, 1.0, 1.06, 0.97, 1.03)]
    sub = Subtractor(background, MaskOptions(method=method))
    for gain in (0.88, 1.0, 1.12):                                             # flicker beyond the training
        frame, truth = _scene(rng, gain=gain, shadow=True)
        mask = clean_silhouette(sub.foreground(frame), MaskOptions(method=method))
        es = (mask ^ truth).sum() / truth.sum()
        assert es < 0.08, f"{method} at gain {gain}: E_S {100 * es:.1f}%"
        assert mask[50:56, 45:70].sum() == 0                                   # the shadow is not foreground
        assert mask[9, 36] == 1                                                # the head is kept


def test_without_shadow_suppression_the_shadow_stays():
    rng = np.random.default_rng(1)
    sub = Subtractor([_scene(rng, person=False)[0]], MaskOptions(shadows=False, keep="all"))
    frame, _ = _scene(rng, shadow=True)
    assert clean_silhouette(sub.foreground(frame), MaskOptions(keep="all"))[50:56, 45:70].mean() > 0.9


def test_clean_silhouette_components_and_holes():
    fg = np.zeros((100, 100), bool)
    fg[20:80, 40:60] = True                                                    # body, 60 px tall
    fg[10:17, 46:54] = True                                                    # head 3 px above it
    fg[85:92, 5:12] = True                                                     # a blob far away
    fg[50, 50] = False                                                         # a pinhole
    fg[30:50, 44:56] = False                                                   # a large hole (kept)
    fg[5, 95] = True                                                           # speckle
    m = clean_silhouette(fg, MaskOptions(close_px=0))
    assert m[12, 50] == 1 and m[88, 8] == 0 and m[5, 95] == 0
    assert m[40, 50] == 0                                                      # the large hole stays open
    fg[30:50, 44:56] = True
    assert clean_silhouette(fg, MaskOptions(close_px=0))[50, 50] == 1           # the pinhole is filled
    assert clean_silhouette(fg, MaskOptions(keep="all", close_px=0))[88, 8] == 1


def _recording(tmp, counts={"vr03": 4, "vr05": 4, "vr13": 4}, images=False):
    rng = np.random.default_rng(2)
    rig = mobo_rig(list(counts))
    rig.sizes[:] = rig.sizes.new_tensor([H, W])
    tmp.mkdir(parents=True)
    write_toml(rig, tmp / "calib.toml", scale=1000.0)                          # mm: converted on the way
    for view, n in counts.items():
        frames = [_scene(rng)[0] for _ in range(n)]
        (tmp / "background").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp / "background" / f"{view}.png"), _scene(rng, person=False)[0])
        if images:
            (tmp / "images" / view).mkdir(parents=True)
            for i, f in enumerate(frames):
                cv2.imwrite(str(tmp / "images" / view / f"img{i:03d}.png"), f)
        else:
            (tmp / "videos").mkdir(exist_ok=True)
            w = cv2.VideoWriter(str(tmp / "videos" / f"{view}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H))
            for f in frames:
                w.write(f)
            w.release()
    return tmp, rig


@pytest.mark.parametrize("images", [False, True])
def test_masks_cli_writes_a_native_sequence(tmp_path, images):
    src, rig = _recording(tmp_path / "rec", images=images)
    assert main(["masks", str(src), "--out", str(tmp_path / "seq"), "--quiet"]) == 0
    seq = Sequence.open(tmp_path / "seq")
    assert seq.views == ["vr03", "vr05", "vr13"] and seq.num_frames == 4
    assert seq.cameras.sizes.tolist() == [[H, W]] * 3
    np.testing.assert_allclose(seq.cameras.T.double().numpy(), rig.T.numpy(), atol=1e-6)   # mm -> m
    _, truth = _scene(np.random.default_rng(0))
    for f in range(4):
        m = seq.mask(f, "vr05")
        assert (m ^ truth).sum() / truth.sum() < 0.1


def test_unequal_frame_counts_name_the_view(tmp_path, capsys):
    src, _ = _recording(tmp_path / "rec", {"vr03": 4, "vr05": 3, "vr13": 4})
    assert main(["masks", str(src), "--out", str(tmp_path / "seq")]) == 2
    err = capsys.readouterr().err
    assert "vr05=3" in err and "different frame counts" in err and len(err.strip().splitlines()) == 1


def test_recording_errors(tmp_path, capsys):
    assert main(["masks", str(tmp_path / "none"), "--out", str(tmp_path / "seq")]) == 2
    assert "recording folder not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["masks", str(tmp_path / "empty"), "--out", str(tmp_path / "seq")]) == 2
    assert "videos/<view>" in capsys.readouterr().err
    src, _ = _recording(tmp_path / "rec")
    (src / "videos" / "vr99.avi").write_bytes((src / "videos" / "vr03.avi").read_bytes())
    assert main(["masks", str(src), "--out", str(tmp_path / "seq")]) == 2
    assert "vr99" in capsys.readouterr().err
    (src / "videos" / "vr99.avi").write_bytes(b"not a video")
    with pytest.raises(InputError, match="vr99.avi"):
        Frames(src / "videos" / "vr99.avi")


def test_a_view_ending_early_is_caught_in_step(tmp_path, monkeypatch, capsys):
    """Containers that do not tell their frame count: the views are read in step and the one
    that ends first is named."""
    import torchtrack.commands.masks as masks
    src, _ = _recording(tmp_path / "rec", {"vr03": 4, "vr05": 4, "vr13": 3})
    init = masks.Frames.__init__

    def unknown_count(self, path):
        init(self, path)
        self.count = -1 if self.files is None else self.count

    monkeypatch.setattr(masks.Frames, "__init__", unknown_count)
    assert main(["masks", str(src), "--out", str(tmp_path / "seq")]) == 2
    assert "views vr13 end at frame 3 while vr03, vr05 go on" in capsys.readouterr().err
