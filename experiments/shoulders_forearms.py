"""The measurements of ``shoulders_forearms.md`` that are not plain ``torchtrack`` commands.

    .venv/bin/python experiments/shoulders_forearms.py true-fit SEQ [--frames 8] [--every 4]
    .venv/bin/python experiments/shoulders_forearms.py true-es SEQ TRACK_DIR... [--every 4]
    .venv/bin/python experiments/shoulders_forearms.py frames SEQ [--frames 16] [--rounds 3]
    .venv/bin/python experiments/shoulders_forearms.py shoulders SEQ ...
    .venv/bin/python experiments/shoulders_forearms.py es-parts SEQ [--every 8]

true-fit: the body's dimensions fitted to the silhouettes at the ground-truth poses, and the E_S they score
there. The body starts from the anthropometric one of the height the true legs imply (as the automatic init's
does); its pose is ``pose_from_joints`` of the true joints; ``search.shapefit.fit_shape`` (the body fit's
own solver, every DOF and part, girths too) fits the shape factors with the poses of ``--frames`` frames,
either spread evenly over the sequence or the ones whose arms are clearest of the trunk
(``arm_clearance`` of the true joints; the body fit used such frames until the hand's length
was tied to the height, see ``shoulders_forearms.md``), with today's factors or with ``ARM_DETAIL`` too; then
E_S of the fitted body at the true poses (re-posed from the joints) of every ``--every``-th frame, all
parts drawn, views vr03, vr05, vr07, vr13, mean over frames and views.
true-es: the same E_S for the body a track fitted (its track.json's), posed by ``pose_from_joints`` of the
track's body model (the articulated one's clavicles and lumbar angles fitted to the joints too).
frames: the bench's frame table (``commands.bench.Bench.frame_row``: ``pipeline.track_frame``, 4 views, the
default DOF set) of the paper's and the articulated body, alternated rounds, one thread.
shoulders: how far the skeleton's shoulders move against its trunk (the axis mid-hip -> neck, the facing
direction from the hips): each shoulder's height above the neck along the axis and its forward offset, their
range and spread, and the height's correlation with the arm's elevation (the upper arm's angle from hanging).
es-parts: where E_S at the true poses comes from: the body fitted as in true-fit (even frames, the forearm and
hand factors too) at the true poses of every ``--every``-th frame; each model-only pixel counted for every part
drawn there, each mask-only pixel for the nearest part (OpenCV's distance transform of each part's silhouette),
as percentages of the masks' area.
"""
from __future__ import annotations

import argparse
import logging

import cv2
import numpy as np
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.commands.bench import Bench
from torchtrack.body.model import JOINT_INDEX, PART_NAMES, BodyModel, DofSet, default_shape, height_from_legs
from torchtrack.body.shape import parameters_for
from torchtrack.fit.render import render_silhouettes, silhouette_error
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.search.shapefit import fit_shape, select_frames

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


def arm_clearance(joints: torch.Tensor, cams: Cameras, half_width: float) -> torch.Tensor:
    """How far the arms are clear of the trunk in the views, per frame: the mean over views and
    over elbows and wrists of the image distance from the trunk's axis (the segment pelvis ->
    neck) in excess of the trunk's half width, in half widths (0: on the trunk's outline or
    over it). A frame of arms hanging at the sides scores little in the side views, where they
    cover the trunk; one with the arms swung or raised scores high.

    joints: (K, 17, 3) world metres (``JOINT_NAMES``);  half_width: the trunk's lateral
    half width in metres (``torso_b``) -> (K,)"""
    names = ("pelvis", "neck", "l_elbow", "r_elbow", "l_wrist", "r_wrist")
    uv = cams.project(joints[:, None, [JOINT_INDEX[n] for n in names]].to(cams.R.dtype))    # (K, V, 6, 2)
    a, b, arm = uv[..., 0, :], uv[..., 1, :], uv[..., 2:, :]
    axis = b - a                                                                 # (K, V, 2)
    length = axis.norm(dim=-1).clamp(min=1e-6)
    t = (((arm - a[..., None, :]) * axis[..., None, :]).sum(-1) / length[..., None] ** 2).clamp(0, 1)
    d = (arm - a[..., None, :] - t[..., None] * axis[..., None, :]).norm(dim=-1)   # (K, V, 4) px
    # the trunk's half width in pixels: its projected length scaled by width / length (upright)
    torso_length = (joints[:, JOINT_INDEX["neck"]] - joints[:, JOINT_INDEX["pelvis"]]).norm(dim=-1)   # (K,)
    half = length * (half_width / torso_length.to(length.dtype)).clamp(min=1e-6)[:, None]
    return (d / half[..., None] - 1).clamp(min=0).mean((1, 2))


def _es(model: BodyModel, joints: torch.Tensor, seq: Sequence, cams, frames: list[int],
        body_model: str = "paper") -> float:
    poses = pose_from_joints(model, joints[frames], body_model=body_model)
    parts = list(range(len(PART_NAMES)))
    es = []
    for k, f in enumerate(frames):
        masks = seq.masks(f, VIEWS)
        drawn = render_silhouettes(model, poses[k:k + 1], cams, parts, masks.shape[-2:])
        es.append(silhouette_error(drawn, (masks > 0).to(torch.uint8))[0])
    return 100 * float(torch.stack(es).mean())


def true_fit(seq_dir: str, count: int, every: int) -> None:
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    joints = seq.groundtruth.double()
    F = len(joints)
    cams = seq.cameras.select(VIEWS).to(dtype=torch.float64)
    true = shape_from_joints(joints)
    base = default_shape(height_from_legs(true["thigh_length"], true["calf_length"]))
    frames = list(range(0, F, every))
    print(f"{seq_dir}: E_S at the true poses, {len(frames)} frames: the skeleton's lengths (girths from height) "
          f"{_es(BodyModel(true, dtype=torch.float64), joints, seq, cams, frames):.3f} %, the anthropometric body "
          f"{_es(BodyModel(base, dtype=torch.float64), joints, seq, cams, frames):.3f} %")
    clear = arm_clearance(joints, cams, base["torso_b"])
    by_clearance = sorted(torch.argsort(torch.nan_to_num(clear, nan=-1.0), descending=True)[:count].tolist())
    config = TrackerConfig(dof="full", hypotheses=1, shadows=True)
    parts = DofSet.named("full").part_indices
    model0 = BodyModel(base, dtype=torch.float64)
    poses = pose_from_joints(model0, joints)
    reference = poses[0, :3].clone()
    for choice, chosen in (("even", select_frames(F, count)), ("arms clear", by_clearance)):
        for arms in (False, True):
            indices = parameters_for(parts, girths=True, arms=arms)
            fit = fit_shape(base, cams, [seq.masks(f, VIEWS) for f in chosen], poses[chosen], config, indices,
                            reference, dtype=torch.float64)
            es = _es(BodyModel(fit.shape, dtype=torch.float64), joints, seq, cams, frames)
            lengths = ", ".join(f"{k} {100 * fit.shape[k]:.1f} (true {100 * true[k]:.1f})"
                                for k in ("upper_arm_length", "lower_arm_length"))
            print(f"  frames {choice} {chosen} (clearance {float(clear[chosen].mean()):.2f}), "
                  f"{'with' if arms else 'without'} forearm/hand factors: E_S {es:.3f} %; {lengths} cm; "
                  + ", ".join(f"{k} x{v:.3f}" for k, v in fit.factors.items()))


def true_es(seq_dir: str, tracks: list[str], every: int) -> None:
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    joints = seq.groundtruth.double()
    cams = seq.cameras.select(VIEWS).to(dtype=torch.float64)
    frames = list(range(0, len(joints), every))
    for t in tracks:
        track = read_track(t)
        body_model = track.config.get("body_model", "paper")
        model = BodyModel(track.body, dtype=torch.float64)
        es = _es(model, joints, seq, cams, frames, body_model)
        print(f"{t} ({body_model} body): E_S at the true poses {es:.3f} % ({len(frames)} frames of {seq_dir})")


def frames_cost(seq_dir: str, count: int, rounds: int) -> None:
    torch.set_num_threads(1)
    bench = Bench(Sequence.open(seq_dir), count)
    times = {"paper": [], "articulated": []}
    for _ in range(rounds):
        for body_model in times:
            times[body_model].append(bench.frame_row("auto", body_model)["ms_per_frame"])
    for body_model, ms in times.items():
        print(f"{body_model}: {', '.join(f'{x:.2f}' for x in ms)} ms/frame (rounds), x"
              + ", ".join(f"{a / b:.2f}" for a, b in zip(ms, times["paper"])) + " the paper body's")


def shoulders(seq_dir: str) -> None:
    j = Sequence.open(seq_dir, dtype=torch.float64).groundtruth.double()
    J = JOINT_INDEX
    neck, hips = j[:, J["neck"]], 0.5 * (j[:, J["l_hip"]] + j[:, J["r_hip"]])
    up = torch.nn.functional.normalize(neck - hips, dim=-1)
    fwd = torch.nn.functional.normalize(torch.linalg.cross(j[:, J["l_hip"]] - j[:, J["r_hip"]], up), dim=-1)
    for side in "lr":
        d = j[:, J[f"{side}_shoulder"]] - neck
        h, f = 100 * (d * up).sum(-1), 100 * (d * fwd).sum(-1)
        arm = torch.nn.functional.normalize(j[:, J[f"{side}_elbow"]] - j[:, J[f"{side}_shoulder"]], dim=-1)
        elevation = torch.rad2deg(torch.acos((-arm * up).sum(-1).clamp(-1, 1)))
        corr = float(torch.corrcoef(torch.stack([h, elevation]))[0, 1])
        print(f"{seq_dir} {side}: shoulder above the neck {float(h.min()):.1f}..{float(h.max()):.1f} cm (sd "
              f"{float(h.std()):.2f}), forwards {float(f.min()):.1f}..{float(f.max()):.1f} cm "
              f"(sd {float(f.std()):.2f}); "
              f"arm elevation {float(elevation.min()):.0f}..{float(elevation.max()):.0f} deg, its correlation with "
              f"the height {corr:.2f}")


def es_parts(seq_dir: str, every: int) -> None:
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    joints = seq.groundtruth.double()
    cams = seq.cameras.select(VIEWS).to(dtype=torch.float64)
    true = shape_from_joints(joints)
    base = default_shape(height_from_legs(true["thigh_length"], true["calf_length"]))
    poses = pose_from_joints(BodyModel(base, dtype=torch.float64), joints)
    chosen = select_frames(len(joints), 8)
    fit = fit_shape(base, cams, [seq.masks(f, VIEWS) for f in chosen], poses[chosen],
                    TrackerConfig(dof="full", hypotheses=1, shadows=True),
                    parameters_for(DofSet.named("full").part_indices, True, True), poses[0, :3].clone(),
                    dtype=torch.float64)
    model = BodyModel(fit.shape, dtype=torch.float64)
    frames = list(range(0, len(joints), every))
    P = pose_from_joints(model, joints[frames])
    kinds = [n[2:] if n[1] == "_" else n for n in PART_NAMES]
    extra, missing, area = dict.fromkeys(kinds, 0.0), dict.fromkeys(kinds, 0.0), 0.0
    for k, f in enumerate(frames):
        m = (seq.masks(f, VIEWS) > 0).numpy()
        drawn = torch.stack([render_silhouettes(model, P[k:k + 1], cams, [i], m.shape[-2:])[0]
                             for i in range(len(PART_NAMES))]).numpy().astype(bool)      # (P, V, H, W)
        union = drawn.any(0)
        for v in range(len(VIEWS)):
            area += m[v].sum()
            only, miss = union[v] & ~m[v], m[v] & ~union[v]
            near = np.stack([cv2.distanceTransform((~drawn[i, v]).astype(np.uint8), cv2.DIST_L2, 3)
                             for i in range(len(PART_NAMES))]).argmin(0)
            for i, n in enumerate(kinds):
                extra[n] += (only & drawn[i, v]).sum()
                missing[n] += (miss & (near == i)).sum()
    print(f"{seq_dir}: E_S at the true poses by part (% of the masks' area), model only / mask only:")
    for n in sorted(extra):
        print(f"  {n}: {100 * extra[n] / area:.2f} / {100 * missing[n] / area:.2f}")
    print(f"  all: {100 * sum(extra.values()) / area:.2f} / {100 * sum(missing.values()) / area:.2f}")


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("true-fit")
    p.add_argument("seqs", nargs="+")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--every", type=int, default=4)
    p = sub.add_parser("true-es")
    p.add_argument("seq")
    p.add_argument("tracks", nargs="+")
    p.add_argument("--every", type=int, default=4)
    p = sub.add_parser("frames")
    p.add_argument("seq")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--rounds", type=int, default=3)
    p = sub.add_parser("shoulders")
    p.add_argument("seqs", nargs="+")
    p = sub.add_parser("es-parts")
    p.add_argument("seq")
    p.add_argument("--every", type=int, default=8)
    args = parser.parse_args()
    if args.what == "shoulders":
        for s in args.seqs:
            shoulders(s)
    elif args.what == "es-parts":
        es_parts(args.seq, args.every)
    elif args.what == "true-fit":
        for s in args.seqs:
            true_fit(s, args.frames, args.every)
    elif args.what == "true-es":
        true_es(args.seq, args.tracks, args.every)
    else:
        frames_cost(args.seq, args.frames, args.rounds)
