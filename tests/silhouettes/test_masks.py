"""Silhouettes from video (torchtrack.silhouettes, ``torchtrack masks``): the background, flicker,
shadows, the selection with and without a hull, the plate's repair, names, the recording folder,
frames kept in step, errors."""
import cv2
import numpy as np
import pytest

from torchtrack.checks import InputError
from torchtrack.commands.cli import main
from torchtrack.silhouettes.background import Background, plate_evidence, shrink, temporal_median
from torchtrack.silhouettes.extract import MaskOptions, ViewMasks, _labelled, match_names
from torchtrack.silhouettes.frames import Frames
from torchtrack.io.pose2sim import write_toml
from torchtrack.io.sequence import Sequence
from torchtrack.synth.synthesize import mobo_rig

H, W = 60, 80


def _scene(rng, gain=1.0, person=True, shadow=False):
    """A textured background, a 'person' rectangle with a head, an optional floor shadow, all
    times ``gain`` (a scalar or per channel (3,))."""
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


def _view(background: np.ndarray, **options) -> ViewMasks:
    return ViewMasks(Background(background, shadows=options.pop("shadows", True)), background.shape[:2],
                     MaskOptions(**options))


def _silhouette(view: ViewMasks, frame: np.ndarray) -> np.ndarray:
    """One view alone (no hull): the raw foreground of the whole image, then the selection."""
    view.box = view.whole
    view.foreground(frame)
    return view.select(None)


def test_subtraction_under_flicker_with_shadow():
    rng = np.random.default_rng(0)
    background = temporal_median([_scene(rng, gain=g, person=False)[0] for g in (0.92, 1.0, 1.06, 0.97, 1.03)])
    view = _view(background)
    for gain in (0.88, 1.0, 1.12):                                             # flicker beyond the training
        frame, truth = _scene(rng, gain=gain, shadow=True)
        mask = _silhouette(view, frame)
        es = (mask ^ truth).sum() / truth.sum()
        assert es < 0.08, f"at gain {gain}: E_S {100 * es:.1f}%"
        assert mask[50:56, 45:70].sum() == 0                                   # the shadow is not foreground
        assert mask[9, 36] == 1                                                # the head is kept


def test_subtraction_under_a_white_balance_shift():
    """Auto white balance scales the channels apart: matched per channel, the background stays
    background, with the automatic threshold and a fixed one (a single brightness gain leaves a
    colour cast of ~20 grey levels over the whole image, above a threshold of 25)."""
    rng = np.random.default_rng(2)
    plate = _scene(rng, person=False)[0]
    for threshold in (0.0, 25.0):
        view = ViewMasks(Background(plate, threshold), plate.shape[:2], MaskOptions())
        for gains in ((0.8, 1.0, 1.2), (1.2, 0.95, 0.8)):
            frame, truth = _scene(rng, gain=np.array(gains))
            mask = _silhouette(view, frame)
            es = (mask ^ truth).sum() / truth.sum()
            assert es < 0.08, f"threshold {threshold}, gains {gains}: E_S {100 * es:.1f}%"


def test_without_shadow_suppression_the_shadow_stays():
    rng = np.random.default_rng(1)
    view = _view(_scene(rng, person=False)[0], shadows=False, keep="all")
    frame, _ = _scene(rng, shadow=True)
    assert _silhouette(view, frame)[50:56, 45:70].mean() > 0.9


def test_one_view_keeps_the_largest_component_and_those_near_it():
    fg = np.zeros((100, 100), np.uint8)
    fg[20:80, 40:60] = 1                                                       # body, 60 px tall
    fg[10:17, 46:54] = 1                                                       # head 3 px above it
    fg[85:92, 5:12] = 1                                                        # a blob far away
    fg[50, 50] = 0                                                             # a pinhole
    fg[30:50, 44:56] = 0                                                       # a large hole (kept)
    view = _view(np.zeros((100, 100, 3), np.uint8), close_px=0)
    view.box, view.raw = view.whole, fg.copy()
    m = view.select(None)
    assert m[12, 50] == 1 and m[88, 8] == 0
    assert m[40, 50] == 0                                                      # the large hole stays open
    fg[30:50, 44:56] = 1
    view.raw = fg.copy()
    assert view.select(None)[50, 50] == 1                                      # the pinhole is filled
    view.options.keep = "all"
    assert view.select(None)[88, 8] == 1


def test_with_a_hull_the_supported_components_are_kept_within_the_support():
    fg = np.zeros((100, 100), np.uint8)
    fg[20:80, 40:60] = 1                                                       # the subject
    fg[30:80, 60:75] = 1                                                       # a bystander touching it
    fg[20:80, 5:20] = 1                                                        # one no other view sees
    support = np.zeros((25, 25), np.uint8)
    support[4:21, 9:16] = 1                                                    # the hull's image: x 36-64
    view = _view(np.zeros((100, 100, 3), np.uint8))
    view.box, view.raw = view.whole, fg
    m = view.select(support)
    assert m[50, 50] == 1 and m[50, 10] == 0                                   # subject kept, the other dropped
    assert m[50, 62] == 1 and m[50, 70] == 0                                   # the touching one cut at the support


def test_match_names_ignores_separators_case_and_leading_zeros(tmp_path, caplog):
    assert match_names(["cam01", "Cam_2", "vr03"], ["cam_01", "cam_02", "vr03"], tmp_path) == {
        "cam01": "cam_01", "Cam_2": "cam_02", "vr03": "vr03"}
    with pytest.raises(InputError, match="no camera named cam9"):
        match_names(["cam9"], ["cam_01"], tmp_path)


@pytest.mark.parametrize("leg", [True, False])
def test_a_plate_region_that_left_is_repaired_but_not_a_person_standing_still(leg):
    """A plate with an object that is gone in every sample is repaired from the samples; a person
    who differs from the plate in every sample, seated still (no motion at all) or with a leg
    moving beside the trunk, keeps the plate: the outline is in the samples, not in the plate."""
    rng = np.random.default_rng(3)
    H, W = 120, 160
    plate = np.clip(rng.normal(120, 30, (H, W, 3)), 0, 255).astype(np.uint8)
    plate = cv2.GaussianBlur(plate, (0, 0), 3)
    left = plate.copy()
    left[10:40, 10:40] = (20, 220, 20)                                         # an object since removed
    samples = []
    for i in range(12):
        s = plate.copy()
        s[60:110, 90:110] = (200, 40, 40)                                      # a trunk standing still
        if leg:
            x = 112 + (i % 3) * 6
            s[80:110, x:x + 5] = (40, 40, 200)                                 # a leg moving beside it
        samples.append(s)
    evidence = plate_evidence(left, samples)
    image, repaired = evidence.repaired(evidence.left())
    assert np.abs(image[15:35, 15:35].astype(int) - plate[15:35, 15:35]).max() <= 2   # the object is gone
    assert repaired[60:110, 90:110].sum() == 0                                 # the trunk is not background
    assert (image[60:110, 90:110] == left[60:110, 90:110]).all()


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
    # the synthetic 2D scene is not a 3D scene: each view alone (the hull's selection in the end-to-end tests)
    assert main(["masks", str(src), "--out", str(tmp_path / "seq"), "--keep", "largest", "--quiet"]) == 0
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
    import torchtrack.silhouettes.frames as masks
    src, _ = _recording(tmp_path / "rec", {"vr03": 4, "vr05": 4, "vr13": 3})
    init = masks.Frames.__init__

    def unknown_count(self, path):
        init(self, path)
        self.count = -1 if self.files is None else self.count

    monkeypatch.setattr(masks.Frames, "__init__", unknown_count)
    assert main(["masks", str(src), "--out", str(tmp_path / "seq")]) == 2
    assert "views vr13 end at frame 3 while vr03, vr05 go on" in capsys.readouterr().err


def test_with_a_hull_small_supported_blobs_away_from_the_subject_are_dropped():
    fg = np.zeros((100, 100), np.uint8)
    fg[10:45, 40:60] = 1                                                       # trunk
    fg[62:95, 40:60] = 1                                                       # legs, 17 px below (a dark gap)
    fg[46:50, 61:65] = 1                                                       # a hand near the trunk
    fg[4:7, 88:92] = 1                                                         # a small blob far away
    support = np.ones((25, 25), np.uint8)                                      # the hull supports all of it
    view = _view(np.zeros((100, 100, 3), np.uint8), open_px=0, close_px=0)
    view.box, view.raw = view.whole, fg
    m = view.select(support)
    assert m[80, 50] == 1 and m[48, 62] == 1                                   # legs and hand kept
    assert m[6, 91] == 0                                                       # the far blob dropped


@pytest.mark.parametrize("coarse", [1, 2])
def test_a_background_copies_its_image_when_it_first_learns(coarse):
    """A background reads its image until it first learns (``update``): then it learns on a copy,
    and its reduced image (at coarse 1 the image itself) follows what it learnt."""
    rng = np.random.default_rng(4)
    image, _ = _scene(rng, person=False)
    given = image.copy()
    bg = Background(image, coarse=coarse)
    brighter = np.clip(image.astype(np.int16) + 60, 0, 255).astype(np.uint8)
    empty = np.zeros((H // coarse, W // coarse), np.uint8)
    bg.update(brighter, empty, empty, (0, 0, W, H))
    assert np.array_equal(image, given)                        # the caller's image untouched
    assert bg.image.mean() > image.mean() + 0.5                # learnt (SLOW of 60 grey levels)
    assert np.array_equal(bg.small, bg.image if coarse == 1 else shrink(bg.image, coarse))


def test_chosen_components_by_table_equal_numpy_gather():
    rng = np.random.default_rng(5)
    for n in (3, 256, 300):
        labels = rng.integers(0, n, (40, 50)).astype(np.int32)
        chosen = rng.random(n) < 0.5
        assert np.array_equal(_labelled(labels, chosen), chosen.astype(np.uint8)[labels])
