"""The coarse-level scorer (torchtrack.search.scoring): the E_S of the tracking's coarsest level."""
import torch

from torchtrack.body.model import DOF_INDEX, BodyModel, DofSet
from torchtrack.fit.render import render_silhouettes, silhouette_error_at
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.search.scoring import CoarseScorer, leg_hypotheses


def test_the_scorer_scores_the_coarsest_level_of_the_full_size_silhouettes(make_cameras):
    """Its silhouettes and cameras, made once at the level, give exactly ``silhouette_error_at``
    at the level's factor on the full-size masks, for single poses and for the leg grid scored a
    leg at a time (``legs``)."""
    cams = make_cameras(azimuths_deg=(90.0, 0.0, -45.0), focal=800.0, size=(480, 640), dtype=torch.float64)
    model = BodyModel(dtype=torch.float64)
    config = TrackerConfig(dof="body")
    parts = DofSet.named(config.resolved(len(cams)).dof).part_indices
    true = model.rest_pose(1)
    true[0, DOF_INDEX["l_hip_flex"]], true[0, DOF_INDEX["r_knee_flex"]] = 0.3, 0.6
    masks = render_silhouettes(model, true, cams, parts)[0]                          # (V, 480, 640)
    factor = config.levels()[0]
    assert factor < 1.0
    scorer = CoarseScorer(cams, masks, config, torch.float64, "cpu")
    assert tuple(scorer.masks.shape[-2:]) == (int(480 * factor), int(640 * factor))
    poses = leg_hypotheses(model, torch.zeros(2))
    ref = silhouette_error_at(model, poses, cams, parts, masks, factor).mean(-1)
    assert torch.equal(scorer(model, poses), ref)
    assert torch.equal(scorer.legs(model, torch.zeros(2), 0.0), ref)
    assert float(ref.std()) > 0.02                                                    # the grid does differ
