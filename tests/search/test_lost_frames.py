"""The absolute judgement of a frame (``search.recovery.unexplained``: E_S far above what a correct body
scores, whatever the frames before) and the closing report of ``track`` on the frames judged lost."""
import logging
import shutil

import pytest
import torch

from torchtrack.body.model import DofSet
from torchtrack.commands.cli import main
from torchtrack.io.track import read_track
from torchtrack.search.recovery import ARMLESS, BOUND, VIEW_BOUND, bounds, lost_report, unexplained
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


def test_bounds_rise_where_the_arms_are_not_drawn():
    assert bounds(DofSet.named("body").part_indices) == (BOUND, VIEW_BOUND)
    for name in ("gait", "gait_feet", "walk"):
        assert bounds(DofSet.named(name).part_indices) == pytest.approx((BOUND + ARMLESS, VIEW_BOUND + ARMLESS))


def test_a_frame_is_unexplained_by_its_mean_or_by_one_view():
    limits = (BOUND, VIEW_BOUND)
    good = torch.full((4,), BOUND - 0.05)
    assert not unexplained(good, None, limits)
    assert unexplained(torch.full((4,), BOUND + 0.01), None, limits)
    one = torch.full((4,), BOUND / 2)
    one[2] = VIEW_BOUND + 0.01                                           # mean still below BOUND
    assert one.mean() < BOUND and unexplained(one, None, limits)
    empty = good.clone()
    empty[1] = 50.0                                                      # a view without anyone: not judged
    assert not unexplained(empty, [True, False, True, True], limits)
    assert unexplained(good, [False] * 4, limits)


def test_report_names_the_camera_far_worse_than_the_others():
    es = torch.full((20, 4), 0.22)
    es[:, 2] = 0.75
    text = lost_report(es, list(range(10, 30)), VIEWS, 10, (BOUND, VIEW_BOUND))
    assert text.startswith("20 of 20 frames judged lost (10-29): view vr07") and "calib check" in text
    two = torch.full((20, 2), 0.22)
    two[:, 1] = 0.75                                                     # two views: no camera to blame
    assert "vr" not in lost_report(two, list(range(20)), ["vr03", "vr13"], 0, (BOUND, VIEW_BOUND)).split(":")[1]


def test_report_tells_a_track_wrong_from_the_start_from_one_lost_later():
    es = torch.full((30, 4), 0.55)
    text = lost_report(es, list(range(30)), VIEWS, 0, (BOUND, VIEW_BOUND))
    assert "30 of 30" in text and "from the first frame" in text and "calibration" in text
    es[:20] = 0.2
    text = lost_report(es, list(range(20, 30)), VIEWS, 0, (BOUND, VIEW_BOUND))
    assert "(20-29)" in text and "after being tracked" in text
    assert lost_report(es, [], VIEWS, 0, (BOUND, VIEW_BOUND)) is None
    assert "0-2, 5, 7-8, 11, ..." in lost_report(torch.full((20, 4), 0.5), [0, 1, 2, 5, 7, 8, 11, 13], VIEWS, 0,
                                                 (BOUND, VIEW_BOUND))


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """A synthetic 4-view walk and a copy with the masks of vr05 and vr07 exchanged (a calibration
    that does not belong to its images)."""
    root = tmp_path_factory.mktemp("lost")
    seq = synthesize(root / "intact", frames=8, views=VIEWS, noise=1.0, seed=1)
    swapped = root / "swapped"
    shutil.copytree(seq, swapped)
    (swapped / "masks" / "vr05").rename(swapped / "masks" / "tmp")
    (swapped / "masks" / "vr07").rename(swapped / "masks" / "vr05")
    (swapped / "masks" / "tmp").rename(swapped / "masks" / "vr07")
    return seq, swapped


def test_track_says_so_when_the_body_explains_no_frame(rigs, tmp_path, caplog):
    intact, swapped = rigs
    with caplog.at_level(logging.WARNING, logger="torchtrack"):
        assert main(["track", str(intact), "--init", "groundtruth", "--out", str(tmp_path / "a"), "--quiet"]) == 0
        assert read_track(tmp_path / "a").lost == [] and "judged lost" not in caplog.text
        assert main(["track", str(swapped), "--init", "groundtruth", "--out", str(tmp_path / "b"), "--quiet"]) == 0
    lost = read_track(tmp_path / "b").lost
    assert len(lost) >= 4   # half: the exchanged views score 40-44 % mean E_S, around BOUND (42 %), and which
    #                         frames cross it moves with float rounding (7 before the trunk was two parts, now 4)
    warning = [r for r in caplog.records if "judged lost" in r.getMessage()]
    assert warning and warning[-1].levelno == logging.WARNING and f"{len(lost)} of 8 frames" in warning[-1].getMessage()
