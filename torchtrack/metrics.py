"""Evaluation metrics (the paper's §5 defines E_S and the ankle error).

* E_S per view: |model XOR observed| / |observed|, the model rendered at the mask's
  resolution, in %, averaged over frames, for every view of the sequence.
* Ankle error: 2D distance in pixels at full resolution between projected tracked and
  ground-truth ankles, over both feet, all frames and the tracking views; mean and RMS.
* MPJPE (mm) over the 12 limb joints; elbow and wrist errors (3D, mm, both sides: what the
  arms' DOFs are judged by); leg swaps (frames where exchanging the legs fits the
  ground truth better); failures (frames whose mean ankle error exceeds 40 px).
* Against another tool's keypoints (``reference_errors``, a TRC read by ``io.trc.read_reference``):
  3D distances (mm) per joint the file gives, mean and median, and over all of them.
"""
from __future__ import annotations

import logging

import torch

from torchtrack.body.model import JOINT_INDEX, LEG_JOINTS, LIMB_JOINTS
from torchtrack.fit.render import silhouette_error, silhouette_error_at
from torchtrack.body.model import JOINT_NAMES
from torchtrack.checks import InputError
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Track
from torchtrack.io.trc import Reference
from torchtrack.search.recovery import bounds, lost_report

log = logging.getLogger(__name__)

FAILURE_PX = 40.0
_LEGS = [(f"l_{n}", f"r_{n}") for n in LEG_JOINTS]


def ankle_errors(cams, joints: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Pixel distances of projected ankles. joints, truth: (F, 17, 3) -> (F, V, 2), NaN where
    the truth is unknown."""
    idx = [JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]
    return (cams.project_known(joints[:, idx]) - cams.project_known(truth[:, idx])).norm(dim=-1)


def joint_errors_mm(joints: torch.Tensor, truth: torch.Tensor, names: list[str]) -> float:
    """Mean 3D distance in mm over the named joints and all frames where the truth is known.
    joints, truth: (F, 17, 3) metres"""
    idx = [JOINT_INDEX[n] for n in names]
    err = (joints[:, idx] - truth[:, idx]).norm(dim=-1)
    return round(float(err[torch.isfinite(err)].mean() * 1000), 2)


def leg_swaps(joints: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(F,) True where the legs exchanged fit the ground truth better. joints, truth: (F, 17, 3)"""
    li = [JOINT_INDEX[a] for a, _ in _LEGS]
    ri = [JOINT_INDEX[b] for _, b in _LEGS]
    dist = lambda a, b: (joints[:, a] - truth[:, b]).norm(dim=-1).nansum(-1)
    same = dist(li, li) + dist(ri, ri)
    swap = dist(li, ri) + dist(ri, li)
    return swap < same


def silhouette_errors(seq: Sequence, track: Track, views: list[str], progress=None,
                      tracked: bool = False) -> torch.Tensor:
    """E_S (fractions) of every tracked frame in the given views: (F, V).
    ``tracked``: the tracking views' columns are ``track.es``, which tracking computed with
    the same function at full size from the unrounded poses (for a track just made in this
    process: nothing is drawn twice); only the other views are drawn. Read from a file, a
    track's E_S is not trusted: it is drawn again. ``progress(i, n)`` is called after each frame."""
    out = torch.zeros(track.num_frames, len(views), dtype=torch.float64)
    known = {v: i for i, v in enumerate(track.views)} if tracked else {}
    for j, v in enumerate(views):
        if v in known:
            out[:, j] = track.es[:, known[v]].double()
    drawn = [j for j, v in enumerate(views) if v not in known]
    frames = range(track.first_frame, track.first_frame + track.num_frames)
    if not drawn:
        if progress:
            progress(track.num_frames, track.num_frames)
        return out
    model = track.model(torch.float64)
    parts = track.parts
    draw = [views[j] for j in drawn]
    cams = seq.cameras.select(draw).to(dtype=torch.float64)
    for i, obs in enumerate(seq.stream(frames, draw)):
        out[i, drawn] = silhouette_error_at(model, track.poses[i:i + 1].double(), cams, parts, obs)[0]
        if progress:
            progress(i + 1, track.num_frames)
    return out


def evaluate(seq: Sequence, track: Track, views: list[str] | None = None, progress=None,
             tracked: bool = False) -> dict:
    """All metrics above as a JSON-ready dict. ``views``: views for E_S (default all of
    the sequence); the ankle error uses the track's views. ``tracked``: the track was just
    made in this process, its E_S of the tracking views is used (``silhouette_errors``).
    ``progress(i, n)`` is called per frame."""
    views = views or seq.views
    F = track.num_frames
    es = silhouette_errors(seq, track, views, progress, tracked) * 100
    result = {
        "sequence": track.sequence, "frames": F, "first_frame": track.first_frame,
        "tracking_views": list(track.views), "es_views": list(views),
        "es_percent": round(float(es.mean()), 3) if F else None,
        "es_percent_per_view": {v: round(float(es[:, i].mean()), 3) for i, v in enumerate(views)} if F else {},
        "seconds_per_frame": track.seconds_per_frame,
        "lost_frames": len(track.lost),
    }
    report = lost_report(track.es, track.lost, track.views, track.first_frame, bounds(track.parts))
    if report:
        result["lost_report"] = report
    if seq.groundtruth is None:
        log.info("%s has no groundtruth.json: joint metrics skipped", seq.path)
        return result
    truth = seq.groundtruth[track.first_frame:track.first_frame + F].double()
    joints = track.joints.double()
    ank = ankle_errors(seq.cameras.select(track.views).to(dtype=torch.float64), joints, truth)  # (F, V, 2)
    valid = torch.isfinite(ank)
    per_frame = ank.nanmean(dim=(1, 2))
    result.update({
        "ankle_px_mean": round(float(ank[valid].mean()), 3),
        "ankle_px_rms": round(float(ank[valid].pow(2).mean().sqrt()), 3),
        "ankle_px_per_view": {v: round(float(ank[:, i][valid[:, i]].mean()), 3) for i, v in enumerate(track.views)},
        "mpjpe_mm": joint_errors_mm(joints, truth, LIMB_JOINTS),
        "elbow_mm_mean": joint_errors_mm(joints, truth, ["l_elbow", "r_elbow"]),
        "wrist_mm_mean": joint_errors_mm(joints, truth, ["l_wrist", "r_wrist"]),
        "leg_swaps": int(leg_swaps(joints, truth).sum()),
        "failures": int((per_frame > FAILURE_PX).sum()),
        "failure_threshold_px": FAILURE_PX,
    })
    return result


def reference_errors(track: Track, reference: Reference) -> dict:
    """3D errors of the track against another tool's keypoints, JSON-ready: per joint the file
    gives, the mean and median distance (mm) over the frames where both are known, the same over
    all of them (``overall``), and what was compared (the file, its markers per joint, the joints
    it lacks, its up axis and units). Track frame i is reference row ``first_frame + i - start``.
    InputError, naming the file, when no frame is in both."""
    rows = torch.arange(track.num_frames) + track.first_frame - reference.start
    inside = (rows >= 0) & (rows < len(reference.joints))
    if not inside.any():
        raise InputError(f"{reference.path}: its {len(reference.joints)} rows (sequence frames {reference.start}-"
                         f"{reference.start + len(reference.joints) - 1}) hold none of the track's frames "
                         f"{track.first_frame}-{track.first_frame + track.num_frames - 1}")
    err = (track.joints.double()[inside] - reference.joints.double()[rows[inside]]).norm(dim=-1) * 1000  # (F, 17)
    stats = lambda e: {"mean_mm": round(float(e.mean()), 1), "median_mm": round(float(e.median()), 1),
                       "count": int(e.numel())}
    per_joint = {}
    for j, name in enumerate(JOINT_NAMES):
        e = err[:, j][torch.isfinite(err[:, j])]
        if name in reference.markers and e.numel():
            per_joint[name] = stats(e)
    known = err[torch.isfinite(err)]
    return {
        "file": str(reference.path), "frames": int(inside.sum()), "units": reference.units,
        "up": reference.up, "up_detected": reference.up_detected, "markers": dict(reference.markers),
        "unmapped": list(reference.unmapped), "unused_markers": list(reference.unused),
        "per_joint": per_joint, "overall": stats(known) if known.numel() else None,
    }


def format_reference(errors: dict) -> str:
    """``reference_errors`` as a table: joint, mean and median (mm), the markers it came from."""
    lines = [f"against {errors['file']} ({errors['frames']} frames, up {errors['up']}"
             f"{' detected' if errors['up_detected'] else ''}, {errors['units']}):",
             f"{'joint':<11} {'mean mm':>8} {'median mm':>9}  marker"]
    for name, e in errors["per_joint"].items():
        lines.append(f"{name:<11} {e['mean_mm']:>8.1f} {e['median_mm']:>9.1f}  {errors['markers'][name]}")
    if errors["overall"]:
        lines.append(f"{'overall':<11} {errors['overall']['mean_mm']:>8.1f} {errors['overall']['median_mm']:>9.1f}")
    if errors["unmapped"]:
        lines.append(f"not in the file (skipped): {', '.join(errors['unmapped'])}")
    return "\n".join(lines)


def mask_errors(reference: Sequence, found: Sequence) -> torch.Tensor:
    """E_S of one sequence's masks against another's of the same frames and views (the
    reference observed; e.g. masks from video against true masks): (F, V) fractions."""
    return torch.stack([silhouette_error(found.masks(f, reference.views)[None], reference.masks(f))[0]
                        for f in range(reference.num_frames)])
