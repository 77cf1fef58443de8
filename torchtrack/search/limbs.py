"""Folded limbs re-searched (beyond the paper, whose model had no arms), and the end stage's
hypotheses.

A forearm that swings faster than the edge search's window reaches is left folded onto the
upper arm: an arm thrown up and out from a bent elbow straightens within a few frames while
the tracked elbow stays at its limit. Folded, the forearm's contour lies within the upper
arm's, its edgels are ambiguous (§4.4) and the real forearm, beyond the window, attracts
nothing. So a forearm whose elbow is flexed by ``FOLDED`` or more is scored, after the
frame's fit, over a grid of shoulder rotation x elbow flexion -- the two DOFs that place the
forearm about a fixed upper arm -- and, where none of those gains, over a coarse grid of the
whole arm (``WHOLE_ARM``), at the coarsest level (``CoarseScorer.product``: the arm drawn once
per grid pose, the rest of the body once); when a grid pose explains clearly more of the
silhouettes (by ``MARGIN`` of E_S), the changed pose is refitted and kept if its full-size
E_S is lower. Unfolded arms are not searched: searched every frame, E_S's preference among
arms in front of the torso flings the other arm into the air.

A calf folds onto its thigh the same way when a knee bends faster than the window follows
(a knee raise at a low frame rate), the ankle then far off while the frames' E_S rises too
slowly to be judged lost. So a knee flexed by ``FOLDED_KNEE`` or more is searched alike,
over knee flexion about the fixed thigh (``CALF``), else over hip x knee flexion
(``WHOLE_LEG``); a true knee raise that reaches ``FOLDED_KNEE`` is left as it is where no
grid pose explains more. The measurements behind both searches: README, Accuracy.

With ``PipelineConfig.end_hypotheses`` K > 1 (``--end-hypotheses``; off by default) the last
stage of a staged set -- ``body``'s head, arms and feet -- is searched after each frame's fit
from K starts: the tracked pose and K - 1 random perturbations of that stage's DOFs, each
perturbed start fitted with that stage alone at the coarsest level (``Tracker.last_stage``),
the best full-size E_S kept where it is lower than the tracked pose's (``refit_ends``): a
local multi-hypothesis search for the small parts, which costs a coarse fit of K - 1 starts
of that stage and K - 1 full-size E_S (its effect: README, Accuracy).
"""
from __future__ import annotations

import functools
import itertools
import logging
from dataclasses import dataclass

import torch

from torchtrack.body.model import DOF_INDEX, PART_INDEX, DofSet
from torchtrack.fit.render import silhouette_error_at
from torchtrack.fit.tracker import Tracker
from torchtrack.search.scoring import CoarseScorer

log = logging.getLogger(__name__)

#: The forearm about the tracked upper arm (5 x 7: the elbow in 0.3 rad steps up to 1.2, where
#: a forearm thrown out lands; from a step 0.3 rad off a fitted forearm longer than the
#: subject's stops short of straight); where that gains nothing, the whole arm
#: (4 x 3 x 3 x 3: too coarse to beat a nearly right arm, it moves one whose upper arm was lost
#: with the forearm; the tracking of the frames after refines its forearm)
FOREARM = (("shoulder_rot", "elbow_flex"),
           list(itertools.product((-1.2, -0.6, 0.0, 0.6, 1.2), (0.0, 0.3, 0.6, 0.9, 1.2, 1.8, 2.5))))
WHOLE_ARM = (("shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow_flex"),
             list(itertools.product((-0.6, 0.2, 1.0, 1.8), (0.2, 1.0, 1.8), (-0.8, 0.0, 0.8), (0.2, 1.2, 2.2))))
#: The calf about the tracked thigh (5); where that gains nothing, hip x knee flexion (5 x 4)
CALF = (("knee_flex",), [(0.0,), (0.5,), (1.0,), (1.5,), (2.0,)])
WHOLE_LEG = (("hip_flex", "knee_flex"), list(itertools.product((-0.4, 0.2, 0.8, 1.4, 2.0), (0.0, 0.6, 1.2, 1.8))))
MARGIN = 0.005           # coarse E_S (fraction) a grid pose must gain over the tracked one
FOLDED = 2.2             # elbow flexion (rad; the limit is 2.6) from which a forearm is re-searched
FOLDED_KNEE = 2.3        # knee flexion (rad; the limit is 2.6) from which a calf is re-searched


@dataclass(frozen=True)
class Limb:
    """A limb whose distal segment can fold onto the proximal one (names without the side):
    the flexion that folds it and from where it counts as folded, the grid about the tracked
    proximal segment and the grid of the whole limb ((DOF names, values)), and its parts."""
    joint: str
    folded: float
    near: tuple
    whole: tuple
    parts: tuple


LIMBS = {"arm": Limb("elbow_flex", FOLDED, FOREARM, WHOLE_ARM, ("upper_arm", "lower_arm")),
         "leg": Limb("knee_flex", FOLDED_KNEE, CALF, WHOLE_LEG, ("thigh", "calf"))}


def tracks(tracker: Tracker, limb: str) -> bool:
    """Whether the tracker's DOF set tracks every DOF the searches of ``limb`` (a key of
    ``LIMBS``) move and the limb's parts: a search must not move what tracking keeps fixed."""
    return _tracks(tracker.dofset, limb)


@functools.cache
def _tracks(dofset: DofSet, limb: str) -> bool:
    """``tracks`` of a DOF set (asked every frame; the answer never changes)."""
    spec, dofs, parts = LIMBS[limb], set(dofset.indices), set(dofset.part_indices)
    return all(DOF_INDEX[f"{s}_{d}"] in dofs for s in "lr" for d in spec.whole[0] + spec.near[0]) \
        and all(PART_INDEX[f"{s}_{p}"] in parts for s in "lr" for p in spec.parts)


def folded_candidate(tracker: Tracker, pose: torch.Tensor, masks: torch.Tensor, limbs: tuple = ("arm",),
                     whole: bool = True) -> torch.Tensor | None:
    """The tracked pose with each folded limb of the kinds ``limbs`` (keys of ``LIMBS``) moved
    to its best grid pose (the near grid, else the whole limb's when ``whole``), when that
    explains the silhouettes better by more than ``MARGIN`` at the coarsest level; else None.

    pose: (1, 36) the tracked pose;  masks: (V, H, W) full size  ->  (1, 36) or None"""
    model = tracker.model
    folded = [(side, limb) for limb in map(LIMBS.get, limbs) for side in "lr"
              if float(pose[0, DOF_INDEX[f"{side}_{limb.joint}"]]) >= limb.folded]
    if not folded:
        return None
    scorer = CoarseScorer(tracker.cams, masks, tracker.config, model.dtype, model.device)
    base = pose[0].clone()
    current = start = float(scorer(model, pose)[0])

    def search(side: str, names: tuple, grid: list) -> bool:
        """Move ``side``'s DOFs ``names`` to the best pose of ``grid`` if it gains ``MARGIN``."""
        nonlocal current
        dofs = [DOF_INDEX[f"{side}_{d}"] for d in names]
        values = model.clamp_to_limits(torch.tensor(grid, dtype=pose.dtype, device=pose.device), dofs)
        es = scorer.product(model, base, [(dofs, values)])
        i = int(torch.argmin(es))
        if float(es[i]) >= current - MARGIN:
            return False
        base[dofs], current = values[i], float(es[i])
        return True

    for side, limb in folded:
        if not search(side, *limb.near) and whole:
            search(side, *limb.whole)
    if current >= start - MARGIN:
        return None
    log.debug("folded limb search: coarse E_S %.1f -> %.1f %%", 100 * start, 100 * current)
    return base[None]


def refit_ends(tracker: Tracker, pose: torch.Tensor, es: torch.Tensor, masks: torch.Tensor,
               generators: list[torch.Generator], K: int,
               crops: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The last stage (``body``: head, arms and feet) searched from K >= 2 starts per sequence
    after the frame's fit: the tracked pose, as the fit left it, and K - 1 random perturbations
    of the stage's DOFs (``Tracker.perturbation``: 0.15 rad; each
    sequence's own generator), each fitted with that stage alone at the coarsest level (the
    trunk and legs stay where the frame's fit put them), all sequences in one batch; a
    sequence's best refit by full-size E_S replaces its pose where it lowers E_S. The tracked
    pose is not refitted: it is the frame's fit at every level already (refitting it too, at
    the coarsest level, would cost as much as a perturbed start). An arm
    whose edgels the ambiguity test took (in front of the torso) or that swung beyond the
    search window stays where the fit left it; a start 0.15 rad away sees other edges.

    pose: (S, 36) the frame's fits;  es: (S, V) their E_S;  masks: (S, V, H, W) full size
    crops: the masks' crops at the coarsest level (``tracker.crops(masks)[:1]``) when the caller
    has them  ->  pose (S, 36), es (S, V), each either kept or a better refit"""
    S = pose.shape[0]
    columns = tracker.stage_columns[-1]
    dofs = tracker.dofs[columns]
    noise = torch.stack([torch.randn(K - 1, len(dofs), generator=g, dtype=pose.dtype) for g in generators])
    starts = pose[:, None].repeat(1, K - 1, 1)                                      # (S, K - 1, 36)
    starts[..., dofs] += noise.to(pose.device) * tracker.perturbation[columns]
    starts = tracker.model.clamp_to_limits(starts.flatten(0, 1))
    fitted, _ = tracker.last_stage.fit(starts, masks, crops)
    fitted_es = silhouette_error_at(tracker.model, fitted, tracker.cams, tracker.parts, masks).reshape(S, K - 1, -1)
    best = fitted_es.mean(-1).argmin(1)                                             # (S,)
    rows = torch.arange(S, device=pose.device)
    better = fitted_es[rows, best].mean(-1) < es.mean(-1)                           # (S,)
    pose = torch.where(better[:, None], fitted.reshape(S, K - 1, -1)[rows, best], pose)
    es = torch.where(better[:, None], fitted_es[rows, best], es)
    if bool(better.any()):
        log.debug("end-stage refit kept for %d of %d sequences", int(better.sum()), S)
    return pose, es
