"""Done-when of issue 10: a synthetic sequence rendered as colour videos (textured background,
lighting flicker, sensor noise, foot shadows, MJPG) -> ``torchtrack masks`` -> ``track``: the
ankle error is within 2 px of tracking the true masks; the masks' E_S against the truth is
reported (and bounded)."""
import shutil

import numpy as np
import pytest

from torchtrack.cli import main
from torchtrack.data.recording import write_recording
from torchtrack.data.sequence import Sequence
from torchtrack.data.synth import synthesize
from torchtrack.export import read_track
from torchtrack.metrics import evaluate


def mask_errors(truth: Sequence, found: Sequence) -> np.ndarray:
    """E_S of the found masks against the true ones: (F, V) fractions."""
    return np.array([[(truth.mask(f, v) ^ found.mask(f, v)).sum() / truth.mask(f, v).sum() for v in truth.views]
                     for f in range(truth.num_frames)])


@pytest.mark.slow
def test_video_to_masks_to_track(tmp_path):
    true_dir = synthesize(tmp_path / "true", frames=8, views=["vr03", "vr05", "vr13"], noise=0, seed=3)
    rec = write_recording(true_dir, tmp_path / "rec", seed=3)
    assert main(["masks", str(rec), "--out", str(tmp_path / "seq"), "--quiet"]) == 0
    shutil.copy(true_dir / "groundtruth.json", tmp_path / "seq")
    truth, found = Sequence.open(true_dir), Sequence.open(tmp_path / "seq")
    es = mask_errors(truth, found)
    print(f"\nmasks E_S against the true masks: mean {100 * es.mean():.2f} %, worst frame {100 * es.max():.2f} %")
    assert es.mean() < 0.08 and es.max() < 0.12
    ankle = {}
    for name, seq in [("true", truth), ("video", found)]:
        out = tmp_path / f"track_{name}"
        assert main(["track", str(seq.path), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 0
        ankle[name] = evaluate(seq, read_track(out))["ankle_px_mean"]
    print(f"ankle error: true masks {ankle['true']:.2f} px, masks from video {ankle['video']:.2f} px")
    assert abs(ankle["video"] - ankle["true"]) <= 2.0
