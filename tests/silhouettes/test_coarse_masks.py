"""Masks decided at half size with their outlines decided again at full size
(``MaskOptions.coarse``): on a synthetic colour recording they equal the full-size masks but
for a few pixels along the outline, and are as close to the true masks."""
import cv2
import numpy as np
import pytest

from torchtrack.io.sequence import Sequence
from torchtrack.metrics import mask_errors
from torchtrack.silhouettes.extract import MaskOptions, write_sequence
from torchtrack.synth.recording import write_recording
from torchtrack.synth.synthesize import synthesize


@pytest.mark.slow
def test_half_size_masks_refined_at_full_size_equal_the_full_size_ones(tmp_path):
    true_dir = synthesize(tmp_path / "true", frames=6, views=["vr03", "vr05", "vr13"], noise=0, seed=5)
    rec = write_recording(true_dir, tmp_path / "rec", seed=5)
    truth = Sequence.open(true_dir)
    found = {c: Sequence.open(write_sequence(rec, tmp_path / f"c{c}", MaskOptions(coarse=c))) for c in (1, 2)}
    near_outline = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))          # 3 px either side
    for view in truth.views:
        for f in range(truth.num_frames):
            full, half = found[1].mask(f, view) > 0, found[2].mask(f, view) > 0
            differ = full ^ half
            outline = cv2.morphologyEx(full.astype(np.uint8), cv2.MORPH_GRADIENT, near_outline) > 0
            assert differ.sum() < 0.03 * full.sum(), (view, f)      # the half-size blocks alone: ~6 %
            assert (differ & ~outline).sum() < 0.15 * differ.sum(), (view, f)
    es = {c: float(mask_errors(truth, s).mean()) for c, s in found.items()}
    assert es[2] < es[1] + 0.005, es                               # within half a point of E_S
