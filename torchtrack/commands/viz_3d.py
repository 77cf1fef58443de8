"""A track in 3D: a Rerun recording (``torchtrack view SEQ DIR --rerun FILE.rrd``).

Why: the 2D overlays, the video and the feet plot show *that* a track fails; a Rerun recording
shows *where*: the cameras, their silhouettes and the body in one scene, scrubbed frame by frame,
beside the plots of E_S per view, the ankle error and the lost frames. Rerun (``rerun-sdk``, the
optional extra ``torchtrack[rerun]``) is made for multi-camera, time-indexed data; its viewer opens
the file (``rerun FILE.rrd``, or the web viewer).

What the recording holds (entity paths; every time-varying entity on the ``frame`` timeline,
whose values are sequence frame numbers, ``Track.first_frame + i``):

* ``world``: metres, z up (``torchtrack.body.model``'s world).
* ``world/cameras/<view>``: the camera's pose (static; ``x_cam = R x_world + T``), with
  ``image`` under it: a pinhole of the view's own K and image size (``Cameras.sizes``; views
  may differ) and, per frame, ``image/silhouette`` (the mask image) and ``image/joints``,
  ``image/bones``: the tracked skeleton projected with the lens distortion, as the tracker
  projects (Rerun's pinhole itself has no distortion, so 3D content it projects can be a few
  pixels off near the image corners; these are not).
* ``world/body/<part>``: each of the 14 parts in its shape frame (static: the head an
  ellipsoid, the others elliptic frusta as triangle meshes), moved per frame by the tracked
  pose's shape frame (``Kinematics.frames``). Parts the track's DOF set did not fit are grey.
* ``world/body/joints``, ``world/body/bones``: the 17 tracked joints (track.json's
  ``joints3d``) and the 16 bones between them; ``world/groundtruth/...`` the same of
  groundtruth.json where the sequence has it, ``world/reference/...`` of another tool's keypoints
  (``--reference FILE.trc``, ``io.trc.read_reference``) where given (unknown joints left out).
* ``plots/E_S/<view>`` (%, the track's views), ``plots/ankle_px`` (the paper's ankle error per
  frame: both ankles over the track's views, where ground truth exists) and ``plots/lost``
  (1 on frames track.json lists as lost, else 0).

Where the sequence came from ``torchtrack masks``, each camera's video frames are logged under
its silhouette, JPEG-encoded (``silhouettes.extract.source_videos``).

Everything is sent as columns (one call per entity for all frames, ``send_columns``), and the
silhouettes as their PNG/JPEG files' bytes, undecoded, so a 340-frame, 6-view track is written
in a few seconds.
"""
from __future__ import annotations

import logging
import math
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import JOINT_INDEX, JOINT_NAMES, PART_NAMES, BodyModel
from torchtrack.checks import InputError
from torchtrack.commands.viz import CENTRE, LEFT, RIGHT, _check, part_colour
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Track
from torchtrack.metrics import ankle_errors

log = logging.getLogger(__name__)

TIMELINE = "frame"
JPEG_QUALITY = 75       # the video frames' (a 2-megapixel frame: ~150 kB)
#: The skeleton's 16 bones as (parent, child) joint names of ``JOINT_NAMES``.
BONES = [("pelvis", "l_hip"), ("pelvis", "r_hip"), ("l_hip", "l_knee"), ("r_hip", "r_knee"),
         ("l_knee", "l_ankle"), ("r_knee", "r_ankle"), ("l_ankle", "l_toe"), ("r_ankle", "r_toe"),
         ("pelvis", "neck"), ("neck", "head"), ("neck", "l_shoulder"), ("neck", "r_shoulder"),
         ("l_shoulder", "l_elbow"), ("r_shoulder", "r_elbow"), ("l_elbow", "l_wrist"), ("r_elbow", "r_wrist")]
BONE_INDEX = np.array([[JOINT_INDEX[a], JOINT_INDEX[b]] for a, b in BONES])       # (16, 2)
UNFITTED = (150, 150, 150)           # RGB of parts the track's DOF set did not fit
TRUTH = (235, 235, 235)              # RGB of the ground truth's joints and bones
REFERENCE = (240, 200, 40)           # RGB of another tool's keypoints (--reference)
_ENCODED = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}   # logged as the files are


def require_rerun():
    """The ``rerun`` module, or an InputError saying what to install."""
    try:
        import rerun
    except ImportError:
        raise InputError("a Rerun recording (--rerun) needs the Rerun SDK, which is not installed: "
                         "pip install 'torchtrack[rerun]'") from None
    return rerun


def _rgb(bgr) -> tuple[int, int, int]:
    return tuple(int(c) for c in bgr[::-1])


def _side_rgb(name: str) -> tuple[int, int, int]:
    return _rgb(LEFT if name.startswith("l_") else RIGHT if name.startswith("r_") else CENTRE)


def frustum_mesh(h: float, a: float, b: float, m: float, segments: int = 24):
    """An elliptic frustum in its shape frame (``torchtrack.body.model``): z in [0, h], semi-axes
    (a, b) at z = 0, (m a, m b) at z = h, both ends capped.
    -> vertices (N, 3), outward unit normals (N, 3), triangles (T, 3) int, counter-clockwise
    seen from outside; N = 4 segments + 2, T = 4 segments."""
    t = 2 * math.pi * np.arange(segments) / segments
    c, s = np.cos(t), np.sin(t)
    ring0 = np.stack([a * c, b * s, np.zeros_like(t)], -1)
    ring1 = np.stack([m * a * c, m * b * s, np.full_like(t, h)], -1)
    side = np.stack([h * b * c, h * a * s, np.full_like(t, -(m - 1) * a * b)], -1)  # d/dt x d/dz of the surface
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    z = np.zeros((segments + 1, 3))
    z[:, 2] = 1.0
    verts = np.concatenate([ring0, ring1, [[0, 0, 0]], ring0, [[0, 0, h]], ring1])
    normals = np.concatenate([side, side, -z, z])
    k, k1 = np.arange(segments), (np.arange(segments) + 1) % segments
    n = segments
    c0, c1 = 2 * n, 3 * n + 1                      # the caps' centres; their rings follow each
    tris = np.concatenate([
        np.stack([k, k1, n + k1], -1), np.stack([k, n + k1, n + k], -1),               # the side
        np.stack([np.full(n, c0), c0 + 1 + k1, c0 + 1 + k], -1),                       # bottom, facing -z
        np.stack([np.full(n, c1), c1 + 1 + k, c1 + 1 + k1], -1),                       # top, facing +z
    ])
    return verts, normals, tris


def _log_static(rec, rr, cams, views: list[str], model: BodyModel, fitted: set[int]) -> None:
    """The world's axes, the cameras (pose and pinhole, each at its own image size) and the
    parts' shapes in their shape frames."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    K, R, T, sizes = (x.double().numpy() for x in (cams.K, cams.R, cams.T, cams.sizes))
    for v, view in enumerate(views):
        rec.log(f"world/cameras/{view}", rr.Transform3D(translation=T[v], mat3x3=R[v],
                                                        relation=rr.TransformRelation.ChildFromParent), static=True)
        height, width = (int(x) for x in sizes[v])
        rec.log(f"world/cameras/{view}/image", rr.Pinhole(image_from_camera=K[v], resolution=[width, height],
                                                          camera_xyz=rr.ViewCoordinates.RDF), static=True)
        rec.log(f"world/cameras/{view}/image/joints",
                rr.Points2D.from_fields(colors=[_side_rgb(n) for n in JOINT_NAMES], radii=2.5), static=True)
        rec.log(f"world/cameras/{view}/image/bones",
                rr.LineStrips2D.from_fields(colors=[_side_rgb(b) for _, b in BONES], radii=1.0), static=True)
    params = model.part_params.double().numpy()            # (P, 4): (h, a, b, m), the head (c, a, b, 1)
    for p, name in enumerate(PART_NAMES):
        colour = _rgb(part_colour(p)) if p in fitted else UNFITTED
        if bool(model.is_ellipsoid[p]):
            c, a, b, _ = params[p]
            rec.log(f"world/body/{name}", rr.Ellipsoids3D(half_sizes=[[a, b, c]], colors=[colour],
                                                          fill_mode=rr.components.FillMode.Solid), static=True)
        else:
            verts, normals, tris = frustum_mesh(*params[p])
            rec.log(f"world/body/{name}", rr.Mesh3D(vertex_positions=verts, vertex_normals=normals,
                                                    triangle_indices=tris, albedo_factor=colour), static=True)
    for path, colours in (("world/body", [_side_rgb(n) for n in JOINT_NAMES]), ("world/groundtruth", [TRUTH]),
                          ("world/reference", [REFERENCE])):
        rec.log(f"{path}/joints", rr.Points3D.from_fields(colors=colours, radii=0.02), static=True)
        rec.log(f"{path}/bones", rr.LineStrips3D.from_fields(
            colors=[_side_rgb(b) for _, b in BONES] if path == "world/body" else colours, radii=0.008), static=True)


def _send_skeleton(rec, rr, path: str, joints: np.ndarray, times, dims: int = 3) -> None:
    """Joints (F, 17, dims) as points and bones at ``path/joints``, ``path/bones``, one row per
    frame; joints not finite (unknown ground truth) and the bones touching them left out."""
    known = np.isfinite(joints).all(-1)                                    # (F, 17)
    bones = joints[:, BONE_INDEX]                                          # (F, 16, 2, dims)
    bone_known = known[:, BONE_INDEX].all(-1)                              # (F, 16)
    Points, Strips = (rr.Points3D, rr.LineStrips3D) if dims == 3 else (rr.Points2D, rr.LineStrips2D)
    index = [rr.TimeColumn(TIMELINE, sequence=times)]
    if known.all():     # the common case: every frame the same count, so the colours' order holds
        rec.send_columns(f"{path}/joints", index, Points.columns(positions=joints.reshape(-1, dims))
                         .partition([joints.shape[1]] * len(joints)))
        rec.send_columns(f"{path}/bones", index, Strips.columns(strips=list(bones.reshape(-1, 2, dims)))
                         .partition([len(BONES)] * len(joints)))
    else:
        rec.send_columns(f"{path}/joints", index, Points.columns(positions=joints[known]).partition(known.sum(1)))
        rec.send_columns(f"{path}/bones", index, Strips.columns(strips=list(bones[bone_known]))
                         .partition(bone_known.sum(1)))


def _silhouettes(seq: Sequence, views: list[str], frames: np.ndarray, threads: int) -> dict[str, tuple[list, list]]:
    """view -> (blobs, media types) of the masks of ``frames``: a native sequence's PNG and JPEG
    files as they are (the viewer decodes them), other masks (MoBo's .pbm, possibly inverted)
    read as ``Sequence.mask`` reads them and encoded as PNG (0 and 255)."""
    def encoded(view: str, f: int) -> tuple[bytes, str]:
        path = Path(seq.frames[view][f])
        kind = _ENCODED.get(path.suffix.lower())
        if seq.layout == "native" and kind is not None:
            return path.read_bytes(), kind
        ok, png = cv2.imencode(".png", seq.mask(f, view) * np.uint8(255), [cv2.IMWRITE_PNG_BILEVEL, 1])
        if not ok:
            raise RuntimeError(f"{path}: OpenCV could not encode the mask as PNG")
        return png.tobytes(), "image/png"

    for view in views:      # settles the per-view inversion (and its warning) before the threads start
        seq.mask(int(frames[0]), view)
    with ThreadPoolExecutor(max(1, threads)) as pool:
        out = {}
        for view in views:
            pairs = list(pool.map(lambda f: encoded(view, int(f)), frames))
            out[view] = ([b for b, _ in pairs], [k for _, k in pairs])
    return out


def _video_frames(seq: Sequence, views: list[str], frames: np.ndarray) -> dict[str, list[bytes]]:
    """view -> JPEG bytes of the video frames ``frames`` (sorted sequence frame numbers) of the
    views whose masks came from a video that still exists (``torchtrack masks``' record)."""
    from torchtrack.silhouettes.extract import source_videos
    from torchtrack.silhouettes.frames import Frames
    wanted, out = set(int(f) for f in frames), {}
    for view, path in source_videos(seq.path).items():
        if view not in views:
            continue
        blobs = []
        for f, img in enumerate(Frames(path)):
            if f > frames[-1]:
                break
            if f in wanted:
                ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                blobs.append(jpg.tobytes())
        if len(blobs) == len(frames):
            out[view] = blobs
        else:
            log.warning("%s: %d of the track's %d frames; its video is not shown", path, len(blobs), len(frames))
    return out


def _send_series(rec, rr, seq: Sequence, track: Track, times: np.ndarray) -> None:
    """E_S per tracking view (%), the ankle error per frame (px, where ground truth exists) and
    the lost frames (1 or 0) as scalar series under ``plots/``."""
    index = [rr.TimeColumn(TIMELINE, sequence=times)]
    es = 100 * track.es.double().numpy()                                  # (F, V) %
    for v, view in enumerate(track.views):
        rec.log(f"plots/E_S/{view}", rr.SeriesLines(names=f"E_S {view} (%)"), static=True)
        rec.send_columns(f"plots/E_S/{view}", index, rr.Scalars.columns(scalars=es[:, v]))
    lost = np.isin(times, np.asarray(track.lost, dtype=np.int64)).astype(np.float64)
    rec.log("plots/lost", rr.SeriesLines(names="lost (1)"), static=True)
    rec.send_columns("plots/lost", index, rr.Scalars.columns(scalars=lost))
    if seq.groundtruth is None:
        return
    cams = seq.cameras.select(list(track.views)).to(dtype=torch.float64)
    err = ankle_errors(cams, track.joints.double(), seq.groundtruth[torch.from_numpy(times)].double())  # (F, V, 2)
    err = err.flatten(1).numpy()
    known = np.isfinite(err).any(1)
    if known.any():
        per_frame = np.nanmean(err[known], axis=1)
        rec.log("plots/ankle_px", rr.SeriesLines(names="ankle error (px)"), static=True)
        rec.send_columns("plots/ankle_px", [rr.TimeColumn(TIMELINE, sequence=times[known])],
                         rr.Scalars.columns(scalars=per_frame))


def _blueprint(rr, views: list[str]):
    """The layout the file opens with: the 3D scene; the cameras' images; the plots."""
    rrb = rr.blueprint
    cameras = [rrb.Spatial2DView(origin=f"/world/cameras/{v}/image", name=v) for v in views]
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="/world", name="3D"),
        rrb.Vertical(rrb.Grid(*cameras), rrb.TimeSeriesView(origin="/plots", name="E_S, ankle error, lost"),
                     row_shares=[2, 1]),
        column_shares=[3, 2]))


def write_recording(seq: Sequence, track: Track, path: str | Path, views: list[str] | None = None,
                    threads: int | None = None, reference: torch.Tensor | None = None) -> Path:
    """Write the Rerun recording of a track (module text: what it holds) to ``path`` (.rrd);
    views default to the track's (any view of the sequence may be shown, each at its own image
    size). ``threads`` read and encode the silhouettes (default: the CPUs); ``reference`` (F_r, 17, 3)
    world metres, NaN where unknown, row k sequence frame k: another tool's joints. Returns the path.
    InputError without the Rerun SDK."""
    rr = require_rerun()
    views = _check(seq, track, views)
    path = Path(path)
    if path.is_dir():
        raise InputError(f"--rerun {path}: is a folder; name the .rrd file to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    times = np.arange(track.first_frame, track.first_frame + track.num_frames, dtype=np.int64)   # (F,)
    cams = seq.cameras.select(views).to(dtype=torch.float64)
    model = track.model(torch.float64)
    kin = forward_kinematics(model, track.poses.double())
    shape_frames = kin.frames.numpy()                                      # (F, P, 4, 4)
    joints = track.joints.double()                                         # (F, 17, 3), as track.json
    uv = cams.project_known(joints).numpy()                                # (F, V, 17, 2) px
    if threads is None:
        threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    images = _silhouettes(seq, views, times, threads)
    videos = _video_frames(seq, views, times)

    rec = rr.RecordingStream("torchtrack", recording_id=f"{track.sequence}-{path.stem}")
    rec.set_log_time_enabled(False)                                       # the frame timeline only
    rec.save(path, default_blueprint=_blueprint(rr, views))
    try:
        rec.send_recording_name(f"{track.sequence}: {', '.join(track.views)}")
        _log_static(rec, rr, cams, views, model, set(track.parts))
        index = [rr.TimeColumn(TIMELINE, sequence=times)]
        for p, name in enumerate(PART_NAMES):
            rec.send_columns(f"world/body/{name}", index, rr.Transform3D.columns(
                translation=shape_frames[:, p, :3, 3], mat3x3=shape_frames[:, p, :3, :3]))
        _send_skeleton(rec, rr, "world/body", joints.numpy(), times)
        if reference is not None:
            rows = torch.full((len(times), *reference.shape[1:]), float("nan"), dtype=torch.float64)
            known = times[times < len(reference)]
            rows[: len(known)] = reference[torch.from_numpy(known)].double()
            _send_skeleton(rec, rr, "world/reference", rows.numpy(), times)
        if seq.groundtruth is not None:
            _send_skeleton(rec, rr, "world/groundtruth", seq.groundtruth[torch.from_numpy(times)].double().numpy(),
                           times)
        for v, view in enumerate(views):
            blobs, kinds = images.pop(view)
            video = videos.pop(view, None)
            if video is not None:                      # under the silhouette, which then lets it show through
                rec.send_columns(f"world/cameras/{view}/image/video", index, rr.EncodedImage.columns(
                    blob=video, media_type=["image/jpeg"] * len(times), draw_order=[-1.0] * len(times)))
            rec.send_columns(f"world/cameras/{view}/image/silhouette", index, rr.EncodedImage.columns(
                blob=blobs, media_type=kinds, opacity=[0.5 if video is not None else 1.0] * len(times)))
            _send_skeleton(rec, rr, f"world/cameras/{view}/image", uv[:, v], times, dims=2)
        _send_series(rec, rr, seq, track, times)
        rec.flush()
    finally:
        rec.disconnect()                                                    # closes the file (its footer)
    log.info("wrote %s (%d frames, %d views, %.1f MB)", path, track.num_frames, len(views),
             path.stat().st_size / 1e6)
    return path


def viewer_command() -> list[str] | None:
    """The Rerun viewer to open a file with: the ``rerun`` beside this Python (a virtual
    environment's, installed by ``torchtrack[rerun]``), else one on PATH; None if neither."""
    beside = Path(sys.executable).parent / "rerun"
    exe = str(beside) if beside.is_file() else shutil.which("rerun")
    return None if exe is None else [exe]


def open_viewer(path: str | Path) -> bool:
    """Start the Rerun viewer on ``path`` in the background (``--spawn``); False (and a warning
    saying how to open it) when no viewer is installed."""
    cmd = viewer_command()
    if cmd is None:
        log.warning("no Rerun viewer found (pip install 'torchtrack[rerun]' installs one); open %s with "
                    "`rerun %s` or drop it on https://app.rerun.io", path, path)
        return False
    subprocess.Popen([*cmd, str(path)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)
    log.info("started the Rerun viewer on %s", path)
    return True
