"""Folded forearms re-searched (beyond the paper, whose model had no arms).

A forearm that swings faster than the edge search's window reaches is left folded onto the
upper arm: dev_cmu131's arm thrown up and out from a bent elbow straightens by 2 rad in
six frames while the tracked elbow stays at its limit (2.6 rad) for the next 40. Folded, the
forearm's contour lies within the upper arm's, its edgels are ambiguous (§4.4) and the real
forearm, beyond the window, attracts nothing. So a forearm whose elbow is flexed by
``FOLDED`` or more is scored, after the frame's fit, over a grid of shoulder rotation x
elbow flexion -- the two DOFs that place the forearm about a fixed upper arm -- at the
coarsest level (``CoarseScorer.product``: the arm drawn once per grid pose, the rest of the
body once); when the best grid pose explains clearly more of the silhouettes (by
``MARGIN`` of E_S), the changed pose is refitted and kept if its full-size E_S is lower.
Unfolded arms are not searched: searched every frame, E_S's preference among arms in front
of the torso flung the other arm into the air (dev_cmu131, 4 views: elbows 45 -> 87 mm).
"""
from __future__ import annotations

import itertools
import logging

import torch

from .body.model import DOF_INDEX, PART_INDEX
from .init import CoarseScorer
from .tracker import Tracker

log = logging.getLogger(__name__)

SHOULDER_ROT = (-1.2, -0.6, 0.0, 0.6, 1.2)
ELBOW_FLEX = (0.0, 0.6, 1.2, 1.8, 2.5)
MARGIN = 0.005           # coarse E_S (fraction) a grid pose must gain over the tracked one
FOLDED = 2.2             # elbow flexion (rad; the limit is 2.6) from which a forearm is re-searched


def tracks_forearms(tracker: Tracker) -> bool:
    """Whether the tracker's DOF set moves both forearms by shoulder rotation and elbow flexion."""
    dofs = set(tracker.dofset.indices)
    return all(DOF_INDEX[f"{s}_{d}"] in dofs for s in "lr" for d in ("shoulder_rot", "elbow_flex")) \
        and all(PART_INDEX[f"{s}_lower_arm"] in tracker.parts for s in "lr")


def forearm_candidate(tracker: Tracker, pose: torch.Tensor, masks: torch.Tensor) -> torch.Tensor | None:
    """The tracked pose with each folded forearm moved to its best grid pose, when that explains
    the silhouettes better by more than ``MARGIN`` at the coarsest level; else None.

    pose: (1, 29) the tracked pose;  masks: (V, H, W) full size  ->  (1, 29) or None"""
    model = tracker.model
    folded = [s for s in "lr" if float(pose[0, DOF_INDEX[f"{s}_elbow_flex"]]) >= FOLDED]
    if not folded:
        return None
    scorer = CoarseScorer(tracker.cams, masks, tracker.config, model.dtype, model.device)
    base = pose[0].clone()
    current = start = float(scorer(model, pose)[0])
    grid = torch.tensor(list(itertools.product(SHOULDER_ROT, ELBOW_FLEX)), dtype=pose.dtype, device=pose.device)
    for side in folded:
        dofs = [DOF_INDEX[f"{side}_shoulder_rot"], DOF_INDEX[f"{side}_elbow_flex"]]
        values = model.clamp_to_limits(grid, dofs)
        es = scorer.product(model, base, [(dofs, values)])
        i = int(torch.argmin(es))
        if float(es[i]) < current - MARGIN:
            base[dofs], current = values[i], float(es[i])
    if current >= start - MARGIN:
        return None
    log.debug("forearm grid: coarse E_S %.1f -> %.1f %%", 100 * start, 100 * current)
    return base[None]
