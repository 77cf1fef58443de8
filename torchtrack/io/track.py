"""The track file ``DIR/track.json`` (README, Data layouts) and ``DIR/track.bvh``; exports to
the formats of other tools (``export_track``; README, Export).

``track.json`` is always replaced atomically (written to a temporary file in the same folder,
then renamed), so a crash or Ctrl-C leaves the last complete version. Poses are stored with
all 36 DOFs in ``DOF_NAMES`` order (the ones a DOF set does not optimize keep their values);
tracks written before the shoulder girdle (no clavicle DOFs) or before the trunk could bend (no
lumbar DOFs either) read with those angles 0.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchtrack.body.model import (DEFAULT_DOF_SET, DOF_INDEX, DOF_NAMES, GIRDLE_DOFS, JOINT_NAMES, LUMBAR_DOFS,
                                   BodyModel, DofSet, default_dof_set, default_shape)
from torchtrack.checks import InputError
from torchtrack.io.outputs import file_target, output_folder, write_bytes

FORMAT = "torchtrack-track/1"
#: The DOF lists a track may hold: this version's, and those of the models before the
#: shoulder girdle (no clavicle DOFs) and before the trunk could bend (no lumbar DOFs either).
_OLDER_DOF_NAMES = (DOF_NAMES, [n for n in DOF_NAMES if n not in GIRDLE_DOFS],
                    [n for n in DOF_NAMES if n not in GIRDLE_DOFS + LUMBAR_DOFS])
OPTIONAL_BODY_KEYS = {"ankle_height", "torso_top"}   # added later; older tracks' bodies derive them (body.model)
_SIZES = ("_length", "_width", "_a", "_b", "_c", "_m", "height")   # body keys that are sizes (> 0)


@dataclass
class Track:
    """A tracked sequence. poses: (F, 36);  joints: (F, 17, 3);  es: (F, V) fractions;
    first_frame: index in the sequence of the first tracked frame;  lost: sequence frames
    judged lost (the body does not explain the silhouettes, ``search.recovery.unexplained``, or
    there is no silhouette);
    kernels: which code computed it, "fused" (the CPU kernels) or "torch" (the PyTorch
    reference), whose results agree to float rounding ("" when unknown)."""
    sequence: str
    views: list
    fps: float
    body: dict
    poses: torch.Tensor
    joints: torch.Tensor
    es: torch.Tensor
    first_frame: int = 0
    seconds_per_frame: float = 0.0
    config: dict = field(default_factory=dict)
    lost: list = field(default_factory=list)
    kernels: str = ""

    @property
    def num_frames(self) -> int:
        return self.poses.shape[0]

    def model(self, dtype=torch.float64) -> BodyModel:
        return BodyModel(self.body, dtype=dtype)

    def check_fits(self, num_frames: int, where) -> None:
        """InputError unless the tracked frames lie within a sequence of ``num_frames``."""
        if self.first_frame + self.num_frames > num_frames:
            raise InputError(f"the track of {self.sequence} has frames beyond the {num_frames} of {where}")

    @property
    def parts(self) -> list[int]:
        """Indices of the parts the track's DOF set fitted (what E_S renders)."""
        dof = self.config.get("dof", DEFAULT_DOF_SET)
        return DofSet.named(default_dof_set(len(self.views)) if dof == "auto" else dof).part_indices

    def to_json(self) -> dict:
        # rounded by numpy: much faster than Python's round() per number on long tracks
        r = lambda t, n: np.round(t.detach().cpu().double().numpy(), n).tolist()
        return {
            "format": FORMAT, "sequence": self.sequence, "views": list(self.views), "fps": self.fps,
            "joint_names": JOINT_NAMES,
            "joints3d": r(self.joints, 5),
            "dof_names": DOF_NAMES, "poses": r(self.poses, 6),
            "body": {k: round(float(v), 5) for k, v in self.body.items()},
            "es": r(100 * self.es, 3),
            "first_frame": self.first_frame,
            "seconds_per_frame": round(self.seconds_per_frame, 5), "config": self.config,
            "lost": [int(f) for f in self.lost], "kernels": self.kernels,
        }


def strict_json(data):
    """``data`` with every float that is not finite (NaN, inf) as None: JSON has no such numbers
    (``null`` means unknown or undefined, e.g. an ankle error without ground-truth ankles)."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: strict_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [strict_json(v) for v in data]
    return data


def write_json_atomic(path: str | Path, data: dict) -> None:
    """Write strict JSON (no NaN or inf: ``null``; ``strict_json``) to ``path`` through a temporary
    file and a rename (``io.outputs.write_bytes``), flushed to the disk first."""
    try:
        text = json.dumps(data, separators=(",", ":"), allow_nan=False)   # one C-encoded string: fast
    except ValueError:
        text = json.dumps(strict_json(data), separators=(",", ":"), allow_nan=False)
    write_bytes(path, text, sync=True)


class Autosave:
    """When to rewrite a growing ``track.json`` while tracking: every ``every`` frames, but never
    sooner after the last write than ``ratio`` times that write's own duration. A track of n
    frames costs O(n) to write, so a fixed interval costs O(n^2) over a long recording (a long
    one would spend longer saving than tracking); this way
    saving stays within ~1/``ratio`` of the run and a crash loses at most that much more.
    Ctrl-C and other exits still write everything (the callers' ``finally``)."""

    def __init__(self, every: int = 25, ratio: float = 20.0):
        self.every, self.ratio = every, ratio
        self.frames = 0                        # frames since the last write
        self.ready_at = 0.0                    # perf_counter time before which no write is due

    def __call__(self, write) -> None:
        """One more frame tracked; ``write()`` if a write is due."""
        self.frames += 1
        if self.frames >= self.every and time.perf_counter() >= self.ready_at:
            start = time.perf_counter()
            write()
            now = time.perf_counter()
            self.frames, self.ready_at = 0, now + self.ratio * (now - start)


def write_track(out_dir: str | Path, track: Track, bvh: bool = True) -> None:
    """Write ``track.json`` (and ``track.bvh``) into ``out_dir``."""
    out_dir = Path(out_dir)
    write_json_atomic(out_dir / "track.json", track.to_json())
    if bvh and track.num_frames:
        from torchtrack.io.bvh import write_bvh  # through a temporary file and a rename too
        write_bvh(out_dir / "track.bvh", track.model(), track.poses.double(), track.fps)


def read_track(path: str | Path) -> Track:
    """Read a track.json (or the track.json in a folder); InputError if it is not one."""
    path = Path(path)
    if path.is_dir():
        path = path / "track.json"
    if not path.is_file():
        raise InputError(f"{path}: not found (expected a track.json or a folder holding one)")
    try:
        d = json.loads(path.read_text())
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise InputError(f"{path}: not a {FORMAT} file")
        missing = sorted(set(default_shape()) - set(d["body"]) - OPTIONAL_BODY_KEYS)
        if missing:
            raise InputError(f"{path}: its body lacks {', '.join(missing)}")
        if d["dof_names"] not in _OLDER_DOF_NAMES:
            raise InputError(f"{path}: its dof_names differ from this version's model")
        numbers = lambda key: torch.from_numpy(np.array(d[key], dtype=np.float64))   # null (unknown): NaN
        poses = numbers("poses").reshape(-1, len(d["dof_names"]))
        if d["dof_names"] != DOF_NAMES:
            poses = torch.zeros(len(poses), len(DOF_NAMES), dtype=poses.dtype).index_copy_(
                1, torch.tensor([DOF_INDEX[n] for n in d["dof_names"]]), poses)
        if not torch.isfinite(poses).all():
            raise InputError(f"{path}: its poses are not all numbers (null, NaN or inf)")
        body = {k: float(v) for k, v in d["body"].items()}
        bad = [k for k, v in body.items() if not math.isfinite(v) or (k.endswith(_SIZES) and v <= 0)]
        if bad:
            raise InputError(f"{path}: its body's values must be finite, its sizes positive: "
                             f"{', '.join(f'{k} {body[k]:g}' for k in bad[:3])}{' ...' if len(bad) > 3 else ''}")
        views, first, config = d["views"], d.get("first_frame", 0), d.get("config", {})
        if not (isinstance(views, list) and all(isinstance(v, str) for v in views)):
            raise InputError(f"{path}: its views are not a list of view names")
        if not (isinstance(first, int) and first >= 0):
            raise InputError(f"{path}: its first_frame ({first!r}) must be a frame number >= 0")
        if not isinstance(config, dict):
            raise InputError(f"{path}: its config must be an object, not {type(config).__name__}")
        return Track(d["sequence"], views, float(d["fps"]), body, poses,
                     numbers("joints3d").reshape(-1, len(JOINT_NAMES), 3),
                     numbers("es").reshape(poses.shape[0], len(views)) / 100,
                     first, float(d.get("seconds_per_frame", 0.0)), config,
                     [int(f) for f in d.get("lost", [])], str(d.get("kernels", "")))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
        raise InputError(f"{path}: not a readable track file ({type(e).__name__}: {e})") from None


#: Export formats and the default output name beside track.json.
EXPORTS = {"bvh": "track.bvh", "trc": "track.trc", "c3d": "track.c3d", "json": "keypoints3d"}


def export_track(track: Track, fmt: str, out: str | Path) -> Path:
    """Write the track as ``fmt`` (bvh: y up, degrees; trc: OpenSim as Pose2Sim writes it; c3d:
    points in metres; json: EasyMocap keypoints3d, a folder of per-frame files) to ``out``."""
    out = Path(out)
    if fmt not in EXPORTS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(EXPORTS)}")
    if not track.num_frames:
        raise InputError(f"{out}: the track has no frames to export")
    if not (math.isfinite(track.fps) and track.fps > 0):
        raise InputError(f"{out}: the track's frame rate is {track.fps} (from the sequence's groundtruth.json?); "
                         f"an export needs a positive one")
    if fmt == "json":
        output_folder(out)
    else:
        file_target(out)
    if fmt == "bvh":
        from torchtrack.io.bvh import write_bvh
        return write_bvh(out, track.model(), track.poses.double(), track.fps)
    if fmt == "trc":
        from torchtrack.io.trc import write_trc
        return write_trc(out, track.joints, JOINT_NAMES, track.fps, track.first_frame)
    if fmt == "c3d":
        from torchtrack.io.c3d import write_c3d
        return write_c3d(out, track.joints, JOINT_NAMES, track.fps, track.first_frame)
    if fmt == "json":
        from torchtrack.io.easymocap import write_keypoints3d
        return write_keypoints3d(out, track.joints, track.first_frame)
    raise InputError(f"--format {fmt!r}: expected one of {', '.join(EXPORTS)}")
