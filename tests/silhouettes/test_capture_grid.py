"""The capture volume's hull (torchtrack.silhouettes.hull): it holds the person seen by views of
different image sizes, and its support covers each view's silhouette but not a figure only one
view sees."""
import cv2
import numpy as np
import torch

from torchtrack.body.model import PART_NAMES, BodyModel
from torchtrack.fit.render import render_silhouettes
from torchtrack.silhouettes.hull import SCALE, CaptureGrid
from torchtrack.synth.synthesize import mobo_rig


def _small(m):
    H, W = m.shape
    return (cv2.resize(m, (W // SCALE, H // SCALE), interpolation=cv2.INTER_AREA) > 0).astype(np.uint8)


def test_the_hull_supports_the_person_in_views_of_two_sizes():
    cams = mobo_rig(["vr03", "vr05", "vr13"])
    cams.sizes[1] = cams.sizes[1] + torch.tensor([40, 64])          # one view larger (padded right, bottom)
    model = BodyModel(dtype=torch.float64)
    pose = model.rest_pose(1)
    parts = list(range(len(PART_NAMES)))
    masks = [render_silhouettes(model, pose, cams.select([v]), parts, tuple(int(s) for s in cams.sizes[k]))[0, 0]
             .numpy() for k, v in enumerate(cams.names)]
    masks[0][20:200, 10:60] = 1                                      # a figure only the first view sees
    grid = CaptureGrid(cams)
    occupied = grid.occupied([grid.near(k, _small(m)) for k, m in enumerate(masks)])
    assert occupied.any() and occupied.mean() < 0.05
    for k, m in enumerate(masks):
        support = grid.support(k, occupied)
        assert support.shape == (int(cams.sizes[k][0]) // SCALE, int(cams.sizes[k][1]) // SCALE)
        person = _small(m)
        if k == 0:
            person[5:50, 2:15] = 0                                   # the figure, at 1/SCALE
        covered = (support & person).sum() / person.sum()
        assert covered > 0.97, (k, covered)
    assert grid.support(0, occupied)[10:45, 4:14].sum() == 0          # no other view sees the figure
