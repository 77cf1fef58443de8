"""Frame health and recovery after loss (beyond the paper, which tracked from the previous
pose only).

Health: a frame's E_S (mean over the tracking views, full size) is compared with the median of
the last ``WINDOW`` healthy frames; a jump by more than ``JUMP`` (relative) and by more than
``JUMP_POINTS`` (absolute) marks the frame unhealthy. E_S itself varies slowly over a walk
with the pose (a raised knee leaves more unexplained than standing), while a loss shows as a jump within
a few frames. A lost leg leaves about as many pixels unexplained whatever the rest of the body
explains, so where the model explains more (``--dof body``, with arms) the same loss is a larger
ratio, and healthy frames of the whole body vary by larger ratios too: the absolute threshold
is the relative one at an E_S of 35 %, that of a model without arms.
A frame whose silhouettes are (nearly) empty in most views is blank: nothing is fitted and it
is listed as lost.

The relative judgement cannot see a track that is wrong from its first frame (a calibration that
does not belong to its images, exchanged cameras, a start pose the initialization missed): its
median is as wrong as the frame. Besides it, each frame is judged absolutely (``unexplained``):
lost when its E_S lies far above what a correct body scores on background-subtraction masks
(``BOUND``, the mean over the tracking views; ``VIEW_BOUND`` for one view alone, a camera
the others disagree with), the bounds raised by ``ARMLESS`` for DOF sets that leave the arms'
silhouette unexplained (``bounds``). The relative judgement starts recovery; the absolute one
lists the frames lost, and ``lost_report`` says what is likely wrong.

Recovery is another batch of hypotheses for the same ``Tracker.fit``: the legs swapped, the
constant-velocity prediction, each leg alone over a grid of hip and knee flexion (a knee
raised to hip height included), and, when the silhouettes' triangulated centroid has moved
away from the pose, the standing leg grid of the initialization at the new place. All are
scored by E_S at the coarsest level; the best ``REFINE`` are fitted and the lowest E_S at
the finest level wins if it beats the tracked pose. Where hypotheses are carried through time
and that fails too, the whole body is placed again (``replaced``: the posture search at every
heading) at most every 10 frames, which the path takes as a restart (``search.hypotheses``).
"""
from __future__ import annotations

import itertools
import logging
import math
import statistics
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from torchtrack.body.model import DOF_INDEX, PART_INDEX
from torchtrack.checks import InputError
from torchtrack.fit.tracker import Tracker
from torchtrack.geometry.triangulation import triangulate_centroid
from torchtrack.search.posture import PostureSearch
from torchtrack.search.scoring import CoarseScorer, leg_hypotheses

log = logging.getLogger(__name__)

WINDOW = 15
JUMP = 1.25
JUMP_POINTS = 0.0875          # E_S fraction above the median: (JUMP - 1) x 35 %
MIN_FOREGROUND = 50           # pixels; fewer in a view: that view sees no one
RECOVERY_HIP = (-0.4, 0.0, 0.4, 0.8, 1.2, 1.6)
RECOVERY_KNEE = (0.05, 0.5, 1.0, 1.5)
MOVED = 0.3                   # metres between centroid and pelvis that call for a global search
REFINE = 8
BOUND = 0.42                  # mean E_S over the tracking views of a frame the body cannot explain
VIEW_BOUND = 0.60             # E_S of one view the body cannot explain, though the others may be
ARMLESS = 0.15                # both bounds higher when the DOF set leaves the arms out (not drawn)


@dataclass
class FrameHealth:
    """es: mean E_S over the tracking views (fraction);  ratio: es over the recent healthy
    median;  healthy: ratio within ``JUMP`` or es within ``JUMP_POINTS`` above the median;
    blank: no silhouette to fit;  recovered: a recovery hypothesis replaced the tracked pose"""
    es: float
    ratio: float
    healthy: bool
    blank: bool = False
    recovered: bool = False


@dataclass
class HealthMonitor:
    """Keeps the recent healthy E_S values and judges each new frame."""
    recent: list = field(default_factory=list)

    def judge(self, es: float) -> FrameHealth:
        ref = statistics.median(self.recent) if self.recent else es
        ratio = es / max(ref, 1e-6)
        return FrameHealth(es, ratio, ratio <= JUMP or es - ref <= JUMP_POINTS)

    def accept(self, health: FrameHealth) -> None:
        """Take a healthy frame's E_S into the reference window."""
        if health.healthy and not health.blank:
            self.recent = (self.recent + [health.es])[-WINDOW:]


def seen(masks: torch.Tensor) -> list[bool]:
    """Per view whether it sees a silhouette (``MIN_FOREGROUND`` pixels or more). masks: (V, H, W)"""
    if masks.dtype == torch.uint8 and masks.device.type == "cpu":   # integers: > 0.5 is nonzero, and
        counts = [cv2.countNonZero(np.ascontiguousarray(m)) for m in masks.numpy()]  # cv2 counts much faster
    else:
        counts = (masks > 0.5).flatten(1).sum(-1).tolist()
    return [c >= MIN_FOREGROUND for c in counts]


def is_blank(masks: torch.Tensor) -> bool:
    """True when fewer than two views see a silhouette. masks: (V, H, W)"""
    return sum(seen(masks)) < 2


def bounds(parts: list[int]) -> tuple[float, float]:
    """The absolute judgement's (mean, one-view) E_S bounds for a model drawn with ``parts``:
    ``BOUND`` and ``VIEW_BOUND``, each ``ARMLESS`` higher where no upper arm is drawn (the DOF
    sets without arms: their silhouette is left unexplained by a correct body too)."""
    armless = not {PART_INDEX["l_upper_arm"], PART_INDEX["r_upper_arm"]} & set(parts)
    return BOUND + ARMLESS * armless, VIEW_BOUND + ARMLESS * armless


def unexplained(es: torch.Tensor, views_seen: list[bool] | None, limits: tuple[float, float]) -> bool:
    """The absolute judgement of one frame: True when the body does not explain the silhouettes,
    its mean E_S over the views that see someone above ``limits[0]`` or one such view's above
    ``limits[1]`` (``bounds``), whatever the frames before. Views without a silhouette say nothing
    of the pose and are left out. es: (V,) fractions;  views_seen: (V,) or None (all)"""
    es = es.detach().double().cpu()
    if views_seen is not None:
        es = es[torch.tensor(views_seen, dtype=torch.bool)]
    if not len(es):
        return True
    return bool(es.mean() > limits[0] or es.max() > limits[1])


def _ranges(frames: list[int], most: int = 4) -> str:
    """[3, 4, 5, 9] -> "3-5, 9" (the first ``most`` runs, then "...")."""
    runs = []
    for f in frames:
        if runs and f == runs[-1][1] + 1:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    text = [f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:most]]
    return ", ".join(text + (["..."] if len(runs) > most else []))


def lost_report(es: torch.Tensor, lost: list[int], views: list[str], first_frame: int,
                limits: tuple[float, float]) -> str | None:
    """One line on the frames judged lost and what is likely wrong, or None when none is: one view
    far worse than the others (with three views or more) -> that camera's calibration or masks;
    every view from the first frame on -> the calibration, the masks or the start pose; else a
    pose or motion lost after being tracked. es: (F, V) fractions of the tracked frames (E_S per
    tracking view);  lost: sequence frame numbers;  limits: ``bounds``."""
    if not lost:
        return None
    F, V = es.shape
    rows = torch.tensor([f - first_frame for f in lost])
    per_view = es[rows].double().median(0).values                        # (V,) over the lost frames
    worst = int(per_view.argmax())
    others = float(per_view[[v for v in range(V) if v != worst]].median()) if V > 1 else float("nan")
    head = f"{len(lost)} of {F} frames judged lost ({_ranges(lost)}): "
    if V >= 3 and per_view[worst] > limits[1] and per_view[worst] > 2 * others and others <= limits[0]:
        return head + (f"view {views[worst]} is explained far worse than the others (median E_S "
                       f"{100 * float(per_view[worst]):.0f} % against {100 * others:.0f} %): its calibration "
                       f"may not belong to its images or be off by some pixels, or its masks are wrong "
                       f"(torchtrack calib check SEQ --align)")
    if lost[0] == first_frame and len(lost) >= F / 2:
        return head + ("every view is explained poorly from the first frame on: check the calibration (cameras "
                       "exchanged, a camera that does not belong to its images, unit, axes) and the masks; or the "
                       "initialization did not find the pose (torchtrack view)")
    return head + ("the body was lost after being tracked: a pose or motion the tracker did not follow, or bad "
                   "masks there (torchtrack view)")


def recovery_hypotheses(tracker: Tracker, pose: torch.Tensor, previous: torch.Tensor | None,
                        masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate poses for a frame where tracking from ``pose`` failed (module docstring),
    within the joint limits, and their E_S at the coarsest level; each leg's grid is scored
    as that leg drawn once per (hip, knee) pair (``CoarseScorer.product``, equal to scoring each pose).

    pose, previous: (1, 36) last healthy pose and the one before it;  masks: (V, H, W)
    -> (K, 36), (K,)"""
    model = tracker.model
    scorer = CoarseScorer(tracker.cams, masks, tracker.config, model.dtype, model.device)
    first = model.clamp_to_limits(tracker.hypotheses(pose, None, previous, kinds=("swap", "velocity")))
    hyps, scores = [first], [scorer(model, first)]
    base = model.clamp_to_limits(pose)[0]
    grid = torch.tensor(list(itertools.product(RECOVERY_HIP, RECOVERY_KNEE)), dtype=pose.dtype, device=pose.device)
    for side in "lr":
        dofs = [DOF_INDEX[f"{side}_hip_flex"], DOF_INDEX[f"{side}_knee_flex"]]
        values = model.clamp_to_limits(grid, dofs)
        p = base.repeat(len(grid), 1)
        p[:, dofs] = values
        hyps.append(p)
        scores.append(scorer.product(model, base, [(dofs, values)]))
    try:
        centre = triangulate_centroid(tracker.cams, masks).to(pose)
    except InputError:
        centre = None
    if centre is not None and float((centre[:2] - pose[0, :2]).norm()) > MOVED:
        heading = float(pose[0, DOF_INDEX["rz"]])
        hyps.append(leg_hypotheses(model, centre, heading))               # within the limits
        scores.append(scorer.legs(model, centre, heading))
    return torch.cat(hyps), torch.cat(scores).to(pose.device)


def recover(tracker: Tracker, pose: torch.Tensor, previous: torch.Tensor | None,
            masks: torch.Tensor) -> tuple[torch.Tensor, float]:
    """The best recovery hypothesis after refinement and its E_S at the finest level.
    pose, previous: (1, 36);  masks: (V, H, W) full size -> (1, 36), E_S"""
    hyps, scores = recovery_hypotheses(tracker, pose, previous, masks)
    order = torch.argsort(scores)[:REFINE]
    fitted, _ = tracker.fit(hyps[order], masks)
    es = tracker.score(fitted, masks)
    i = int(torch.argmin(es))
    return fitted[i:i + 1], float(es[i])


def replaced(tracker: Tracker, pose: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """The whole body placed again where recovery failed: the posture search's trunk and limb
    steps (``search.posture``: the heading within a few tenths of a radian, either facing) at
    the tracked pose's place, facing its way and turned by a quarter turn, so that every heading
    is within reach (with two views a lost body turns freely while explaining the silhouettes
    about as well, by up to 2 rad); the tracked pose among the starts; all fitted, the lowest
    E_S kept. pose: (1, 36);  masks: (V, H, W) full size -> (1, 36)"""
    search = PostureSearch(tracker.model, tracker.cams, masks, tracker.config, pose[0, :3].detach().cpu())
    turned = pose.clone()
    turned[0, DOF_INDEX["rz"]] += math.pi / 2
    poses, _ = search.fit(torch.cat([search.place(pose, keep=True), search.place(turned)]))
    return poses[:1]
