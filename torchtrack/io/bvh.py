"""BVH motion capture: reading (any channel order, unit, up axis), forward kinematics of the
file's skeleton, mapping common skeletons to the 17 joints of ``JOINT_NAMES``, resampling,
and writing torchtrack poses as BVH.

Conventions (the world frame is ``torchtrack.body.model``'s):

* A joint's local transform is ``T(offset + position channels) @ R``, with ``R`` the product
  of its rotation channels in the order they are listed (``CHANNELS 3 Zrotation Xrotation
  Yrotation`` is ``Rz @ Rx @ Ry``), angles in degrees, right-handed rotations.
* ``read_bvh`` converts lengths to metres (``unit`` given, or detected from the leg length)
  and keeps the file's axes. ``motion_joints`` returns world joints in torchtrack's frame:
  z up (the file's up axis: the one from the feet to the head in the rest pose, or ``up``),
  the rest pose's left (left hip minus right hip) along +y, metres.
* Joint mapping: ``pelvis`` = midpoint of the hips; ``head`` = midpoint of the head joint and
  the end of its chain (the head top), or the end site of the neck when there is no head
  joint; ``l_toe`` = the end of the foot's chain (the toe tip end site); ``neck`` = the base of
  the neck (``lowerneck`` before ``Neck``); shoulders are the upper-arm joints (``LeftArm``
  before ``LeftShoulder``, which is the clavicle in CMU/Mixamo conversions).
* ``write_bvh`` writes torchtrack's tree (one BVH joint per model joint, the 6 root channels
  and three rotation channels per joint) in the usual y-up convention (forward +z, left +x,
  as in CMU conversions) or in torchtrack's own z-up frame; reading it back with
  ``read_bvh`` + ``motion_joints`` reproduces ``forward_kinematics(model, poses).joints``.
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchtrack.body.model import JOINT_NAMES, JOINTS, NUM_DOFS, BodyModel
from torchtrack.checks import InputError, check_shape
from torchtrack.io.outputs import write_bytes

logger = logging.getLogger(__name__)

#: Length units (metres per file unit). ``cmu`` is the CMU ASF unit (length 0.45: 1/0.45 inch).
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "cmu": 0.0254 / 0.45}
_LEG_LENGTH = 0.85  # hip-knee-ankle length of an adult, metres (unit detection)

_POSITION = {"xposition": 0, "yposition": 1, "zposition": 2}
_ROTATION = {"xrotation": 0, "yrotation": 1, "zrotation": 2}


@dataclass
class Motion:
    """A BVH file: the skeleton and its frames.

    names: J node names (end sites are named ``<parent>#end``);  parents: J parent indices
    (-1 for the root);  end_site: J flags;  offsets: (J, 3) metres in the file's axes;
    channels: J tuples of channel names (lower case);  frames: (F, C) channel values,
    positions in metres and angles in degrees;  frame_time: seconds;  unit, scale: the unit
    read and metres per file unit;  source: the file (for messages)
    """
    names: list
    parents: list
    end_site: list
    offsets: np.ndarray
    channels: list
    frames: np.ndarray
    frame_time: float
    unit: str = "m"
    scale: float = 1.0
    source: str = "<bvh>"

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def channel_start(self) -> list[int]:
        starts, c = [], 0
        for ch in self.channels:
            starts.append(c)
            c += len(ch)
        return starts


# ---- reading ---------------------------------------------------------------------------

def read_bvh(path: str | Path, unit: str | None = None) -> Motion:
    """Read a BVH file. ``unit`` is one of ``UNITS`` or None to detect it from the leg length.

    Raises InputError naming the file when it cannot be read or parsed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: BVH file not found")
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise InputError(f"{path}: cannot read this file ({e.strerror})") from None
    return parse_bvh(text, source=str(path), unit=unit)


def parse_bvh(text: str, source: str = "<bvh>", unit: str | None = None) -> Motion:
    """Parse BVH text (see ``read_bvh``); ``source`` names it in error messages."""
    if unit is not None and unit not in UNITS:
        raise InputError(f"{source}: unknown unit {unit!r} (expected one of {', '.join(UNITS)})")
    tok = text.split()
    if not tok or tok[0].upper() != "HIERARCHY":
        raise InputError(f"{source}: not a BVH file (it does not start with HIERARCHY)")
    names, parents, end_site, offsets, channels = [], [], [], [], []
    stack, pending, i = [], None, 1

    def need(n):
        if i + n > len(tok):
            raise InputError(f"{source}: the file ends inside the HIERARCHY section")

    def number(s, what):
        try:
            return float(s)
        except ValueError:
            raise InputError(f"{source}: expected a number for {what}, found {s!r}") from None

    while True:
        need(1)
        t = tok[i]
        key = t.upper()
        if key in ("ROOT", "JOINT"):
            need(2)
            if key == "ROOT" and names:
                raise InputError(f"{source}: more than one ROOT (only one skeleton per file is supported)")
            if key == "JOINT" and not stack:
                raise InputError(f"{source}: JOINT {tok[i + 1]} outside of the ROOT's braces")
            pending = (tok[i + 1], False)
            i += 2
        elif key == "END":
            need(2)
            if not stack:
                raise InputError(f"{source}: End Site outside of a joint")
            pending = (f"{names[stack[-1]]}#end", True)
            i += 2
        elif t == "{":
            if pending is None:
                raise InputError(f"{source}: '{{' without a ROOT, JOINT or End Site before it")
            names.append(pending[0])
            end_site.append(pending[1])
            parents.append(stack[-1] if stack else -1)
            offsets.append((0.0, 0.0, 0.0))
            channels.append(())
            stack.append(len(names) - 1)
            pending = None
            i += 1
        elif t == "}":
            if not stack:
                raise InputError(f"{source}: unbalanced '}}' in the HIERARCHY")
            stack.pop()
            i += 1
        elif key == "OFFSET":
            need(4)
            if not stack:
                raise InputError(f"{source}: OFFSET outside of a joint")
            offsets[stack[-1]] = tuple(number(s, f"the OFFSET of {names[stack[-1]]}") for s in tok[i + 1:i + 4])
            i += 4
        elif key == "CHANNELS":
            need(2)
            if not stack:
                raise InputError(f"{source}: CHANNELS outside of a joint")
            n = int(number(tok[i + 1], f"the channel count of {names[stack[-1]]}"))
            need(2 + n)
            ch = tuple(c.lower() for c in tok[i + 2:i + 2 + n])
            bad = [c for c in ch if c not in _POSITION and c not in _ROTATION]
            if bad:
                raise InputError(f"{source}: joint {names[stack[-1]]} has unknown channel {bad[0]!r}")
            channels[stack[-1]] = ch
            i += 2 + n
        elif key == "MOTION":
            i += 1
            break
        else:
            raise InputError(f"{source}: unexpected {t!r} in the HIERARCHY section")
    if stack:
        raise InputError(f"{source}: unbalanced braces (MOTION inside joint {names[stack[-1]]})")
    if not names:
        raise InputError(f"{source}: no ROOT joint in the HIERARCHY")

    # MOTION: "Frames: N" and "Frame Time: t" (the colon may be glued or spaced)
    head = " ".join(tok[i:i + 6])
    m = re.match(r"Frames\s*:\s*(\d+)\s+Frame\s+Time\s*:\s*([-+0-9.eE]+)", head, re.IGNORECASE)
    if not m:
        raise InputError(f"{source}: MOTION section lacks 'Frames:' and 'Frame Time:'")
    n_frames, frame_time = int(m.group(1)), float(m.group(2))
    consumed = len(m.group(0).split())
    values = tok[i + consumed:]
    n_ch = sum(len(c) for c in channels)
    if frame_time <= 0:
        raise InputError(f"{source}: Frame Time must be positive, got {frame_time}")
    if n_ch == 0:
        raise InputError(f"{source}: the skeleton has no channels")
    try:
        data = np.asarray(values, dtype=np.float64)
    except ValueError:
        raise InputError(f"{source}: the MOTION section has non-numeric values") from None
    if data.size < n_frames * n_ch:
        have = data.size // n_ch
        if have == 0:
            raise InputError(f"{source}: header says {n_frames} frames of {n_ch} channels, "
                             f"but the file holds {data.size} values")
        logger.warning("%s: header says %d frames but only %d are complete; using those", source, n_frames, have)
        n_frames = have
    if n_frames == 0:
        raise InputError(f"{source}: the file has no frames")
    frames = data[:n_frames * n_ch].reshape(n_frames, n_ch)
    motion = Motion(names, parents, end_site, np.asarray(offsets, dtype=np.float64), channels, frames,
                    frame_time, "m", 1.0, source)
    if unit is None:
        unit = detect_unit(motion)
        logger.info("%s: detected length unit %s", source, unit)
    scale = UNITS[unit]
    motion.offsets = motion.offsets * scale
    for j, ch in enumerate(channels):
        s = motion.channel_start[j]
        for k, c in enumerate(ch):
            if c in _POSITION:
                motion.frames[:, s + k] *= scale
    motion.unit, motion.scale = unit, scale
    return motion


def detect_unit(motion: Motion) -> str:
    """The unit of ``UNITS`` that makes the rest leg (hip-knee-ankle) closest to 0.85 m;
    without recognisable leg joints, the rest skeleton's extent is taken for 1.7 m."""
    rest = rest_positions(motion)
    try:
        jm = map_joints(motion)
        leg = []
        for s in "lr":
            h, k, a = (jm[f"{s}_{n}"][0] for n in ("hip", "knee", "ankle"))
            leg.append(np.linalg.norm(rest[k] - rest[h]) + np.linalg.norm(rest[a] - rest[k]))
        leg = float(np.mean(leg))
    except InputError:
        leg = 0.5 * float((rest.max(0) - rest.min(0)).max())
    if not leg > 0:
        raise InputError(f"{motion.source}: cannot detect the length unit (degenerate skeleton); give the unit")
    return min(UNITS, key=lambda u: abs(math.log(leg * UNITS[u] / _LEG_LENGTH)))


# ---- kinematics ------------------------------------------------------------------------

def _axis_rotation(axis: int, deg: np.ndarray) -> np.ndarray:
    """Right-handed rotations about x, y or z: deg (F,) -> (F, 3, 3)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def world_positions(motion: Motion, frames: np.ndarray | None = None) -> np.ndarray:
    """Forward kinematics of the file's skeleton: (F, J, 3) node positions, metres, file axes.

    ``frames`` (F, C) defaults to the motion's frames; pass zeros for the rest pose."""
    data = motion.frames if frames is None else frames
    F, J = data.shape[0], len(motion.names)
    pos = np.zeros((F, J, 3))
    rot = np.zeros((F, J, 3, 3))
    starts = motion.channel_start
    for j in range(J):
        t = np.broadcast_to(motion.offsets[j], (F, 3)).copy()
        R = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        for k, c in enumerate(motion.channels[j]):
            v = data[:, starts[j] + k]
            if c in _POSITION:
                t[:, _POSITION[c]] += v
            else:
                R = R @ _axis_rotation(_ROTATION[c], v)
        p = motion.parents[j]
        if p < 0:
            pos[:, j], rot[:, j] = t, R
        else:
            pos[:, j] = pos[:, p] + (rot[:, p] @ t[..., None])[..., 0]
            rot[:, j] = rot[:, p] @ R
    return pos


def rest_positions(motion: Motion) -> np.ndarray:
    """Node positions with every channel at zero: (J, 3)."""
    return world_positions(motion, np.zeros((1, motion.frames.shape[1])))[0]


# ---- joint mapping ---------------------------------------------------------------------

_SIDED = {  # candidate base names per joint, in order of preference
    "hip": ("upleg", "upperleg", "thigh", "femur", "hip"),
    "knee": ("leg", "knee", "lowerleg", "shin", "calf", "tibia"),
    "ankle": ("foot", "ankle"),
    "shoulder": ("arm", "upperarm", "humerus", "shoulder"),
    "elbow": ("forearm", "lowerarm", "elbow", "radius"),
    "wrist": ("wrist", "hand"),
}
_NECK = ("lowerneck", "neckbase", "neck", "neck0", "neck1")
_HEAD = ("head",)
_BASES = {b for v in _SIDED.values() for b in v}


def _normalize(name: str) -> tuple[str | None, str]:
    """Side ('l', 'r' or None) and base of a joint name: 'mixamorig:LeftUpLeg' -> ('l', 'upleg'),
    'l_hip' -> ('l', 'hip'), 'Bip01 R Calf' -> ('r', 'calf'), 'Neck' -> (None, 'neck')."""
    n = re.split(r"[:|]", name)[-1].lower()
    n = re.sub(r"[^a-z0-9]", "", n)
    n = re.sub(r"^bip0*1", "", n)
    for word, side in (("left", "l"), ("right", "r")):
        if n.startswith(word):
            return side, n[len(word):]
        if n.endswith(word):
            return side, n[:-len(word)]
    if n[:1] in ("l", "r") and n[1:] in _BASES:
        return n[0], n[1:]
    if n[-1:] in ("l", "r") and n[:-1] in _BASES:
        return n[-1], n[:-1]
    return None, n


def _chain_end(motion: Motion, rest: np.ndarray, j: int) -> int | None:
    """The end site below node j farthest from it in the rest pose (None without one)."""
    children = {}
    for k, p in enumerate(motion.parents):
        children.setdefault(p, []).append(k)
    best, best_d, todo = None, -1.0, list(children.get(j, []))
    while todo:
        k = todo.pop()
        if motion.end_site[k]:
            d = float(np.linalg.norm(rest[k] - rest[j]))
            if d > best_d:
                best, best_d = k, d
        todo.extend(children.get(k, []))
    return best


def map_joints(motion: Motion) -> dict[str, tuple[int, ...]]:
    """Which BVH nodes give each of the 17 joints: name -> node indices to average (empty
    when unknown). Raises InputError when a hip, knee, ankle, shoulder, elbow or wrist cannot
    be recognised."""
    found: dict[tuple, list] = {}
    for j, name in enumerate(motion.names):
        if motion.end_site[j]:
            continue
        side, base = _normalize(name)
        found.setdefault((side, base), []).append(j)

    def pick(side, bases):
        for b in bases:
            if (side, b) in found:
                return found[(side, b)][0]
        return None

    out: dict[str, tuple[int, ...]] = {}
    missing = []
    for s in "lr":
        for joint, bases in _SIDED.items():
            j = pick(s, bases)
            if j is None:
                missing.append(f"{s}_{joint}")
            out[f"{s}_{joint}"] = () if j is None else (j,)
    if missing:
        raise InputError(f"{motion.source}: cannot recognise the joints {', '.join(missing)} among "
                         f"{', '.join(n for n, e in zip(motion.names, motion.end_site) if not e)}")
    rest = rest_positions(motion)
    out["pelvis"] = (out["l_hip"][0], out["r_hip"][0])
    for s in "lr":
        end = _chain_end(motion, rest, out[f"{s}_ankle"][0])
        out[f"{s}_toe"] = () if end is None else (end,)
    neck, head = pick(None, _NECK), pick(None, _HEAD)
    out["neck"] = () if neck is None else (neck,)
    if head is not None:
        end = _chain_end(motion, rest, head)
        out["head"] = (head,) if end is None else (head, end)
    elif neck is not None:
        end = _chain_end(motion, rest, neck)
        out["head"] = () if end is None else (end,)
    else:
        out["head"] = ()
    unknown = [n for n in JOINT_NAMES if not out[n]]
    if unknown:
        logger.warning("%s: no node for %s; these joints are NaN", motion.source, ", ".join(unknown))
    return {n: out[n] for n in JOINT_NAMES}


def world_rotation(motion: Motion, up: str | None = None) -> np.ndarray:
    """The rotation (3, 3) from the file's axes to torchtrack's world (z up, rest left +y).

    ``up`` ('x', 'y', 'z', optionally signed like '-z') overrides the detected up axis."""
    rest = rest_positions(motion)
    jm = map_joints(motion)
    feet = np.mean([rest[jm["l_ankle"][0]], rest[jm["r_ankle"][0]]], 0)
    top_nodes = jm["head"] or jm["neck"] or (jm["l_shoulder"][0], jm["r_shoulder"][0])
    if up is None:
        d = rest[list(top_nodes)].mean(0) - feet
        k = int(np.argmax(np.abs(d)))
        z = np.zeros(3)
        z[k] = math.copysign(1.0, d[k])
    else:
        m = re.fullmatch(r"([+-]?)([xyz])", up.strip().lower())
        if not m:
            raise InputError(f"{motion.source}: unknown up axis {up!r} (expected x, y or z)")
        z = np.zeros(3)
        z["xyz".index(m.group(2))] = -1.0 if m.group(1) == "-" else 1.0
    left = rest[jm["l_hip"][0]] - rest[jm["r_hip"][0]]
    left = left - (left @ z) * z
    if np.linalg.norm(left) < 1e-9:
        left = rest[jm["l_shoulder"][0]] - rest[jm["r_shoulder"][0]]
        left = left - (left @ z) * z
    if np.linalg.norm(left) < 1e-9:
        raise InputError(f"{motion.source}: cannot tell left from right in the rest pose")
    y = left / np.linalg.norm(left)
    k = int(np.argmax(np.abs(y)))
    if abs(y[k]) > math.cos(math.radians(10.0)):   # snap a nearly axis-aligned rest pose
        y = np.zeros(3)
        y[k] = math.copysign(1.0, left[k])
    x = np.cross(y, z)
    return np.stack([x, y, z])


def motion_joints(motion: Motion, fps: float | None = None, up: str | None = None) -> np.ndarray:
    """The 17 joints of ``JOINT_NAMES`` per frame in torchtrack's world frame, metres:
    (F, 17, 3), NaN where a joint has no node. ``fps`` resamples (linear interpolation over
    time, frames at k / fps within the motion's duration)."""
    jm = map_joints(motion)
    pos = world_positions(motion) @ world_rotation(motion, up).T       # (F, J, 3)
    out = np.full((pos.shape[0], len(JOINT_NAMES), 3), np.nan)
    for i, n in enumerate(JOINT_NAMES):
        if jm[n]:
            out[:, i] = pos[:, list(jm[n])].mean(1)
    if fps is None or abs(fps * motion.frame_time - 1.0) < 1e-3:   # same rate up to rounding
        return out
    return resample(out, motion.fps, fps)


def resample(x: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """Linear resampling over time of (F, ...) samples at ``fps_in`` to ``fps_out``."""
    if fps_out <= 0:
        raise ValueError(f"fps must be positive, got {fps_out}")
    F = x.shape[0]
    duration = (F - 1) / fps_in
    n = int(math.floor(duration * fps_out + 1e-3)) + 1
    t = np.arange(n) * (fps_in / fps_out)
    i0 = np.clip(np.floor(t).astype(int), 0, F - 1)
    i1 = np.clip(i0 + 1, 0, F - 1)
    w = (t - i0).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] * (1 - w) + x[i1] * w


# ---- writing ---------------------------------------------------------------------------

def _file_axes(up: str) -> np.ndarray:
    """P with file = P @ world: y-up (forward +z, left +x) or torchtrack's z-up frame."""
    if up == "y":
        return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    if up == "z":
        return np.eye(3)
    raise ValueError(f"up must be 'y' or 'z', got {up!r}")


def write_bvh(path: str | Path, model: BodyModel, poses: torch.Tensor, fps: float = 30.0, up: str = "y") -> Path:
    """Write poses of torchtrack's body model as a BVH file (degrees, metres).

    poses: (F, 36) in ``DOF_NAMES`` order. Every model joint becomes a BVH joint named after
    its rest position (``pelvis`` the root, ``lumbar`` under the neck and shoulders, ``l_hip``,
    ``l_knee`` ...) with rotation channels
    in the model's DOF order, so their product is the model's product of exponentials (all
    rest frames are world-aligned, so each DOF is a rotation about a signed world axis: the
    channel of that axis, the angle negated for a negative axis). End sites: the head centre
    below the neck, the toe tips below the ankles, the hand tips below the wrists.
    ``up='y'`` writes the common y-up convention (forward +z, left +x), ``'z'`` torchtrack's
    world axes."""
    check_shape(poses, ("F", NUM_DOFS), "poses")
    if poses.shape[0] == 0:
        raise ValueError("poses: no frames to write")
    P = _file_axes(up)
    pts = {n: np.asarray(q, np.float64) for n, q in model.rest_points.items()}   # the joints and ``lumbar``
    pose = poses.detach().to("cpu", torch.float64).numpy()
    letters = "XYZ"
    children: dict[str | None, list] = {}
    for j in JOINTS:
        children.setdefault(j.parent, []).append(j)
    at = {j.name: j.at for j in JOINTS}
    ends = {"neck": pts["head"] - pts["neck"],
            "l_ankle": pts["l_toe"] - pts["l_ankle"], "r_ankle": pts["r_toe"] - pts["r_ankle"],
            "l_wrist": np.array([0.0, 0.0, -model.shape["hand_length"]]),
            "r_wrist": np.array([0.0, 0.0, -model.shape["hand_length"]])}
    columns: list[tuple[int, float]] = []   # (DOF index or -1 for a zero channel, sign)
    lines = ["HIERARCHY"]
    dof = 0

    def rot_channels(j):
        nonlocal dof
        names, used = [], set()
        for name, (kind, axis), _, _ in j.dofs:
            a = P @ np.asarray(axis, dtype=np.float64)
            k = int(np.argmax(np.abs(a)))
            if kind == "prismatic":
                dof += 1
                continue
            names.append(f"{letters[k]}rotation")
            used.add(k)
            columns.append((dof, float(np.sign(a[k]))))
            dof += 1
        for k in range(3):   # pad to three rotation channels (zeros) for tools that expect them
            if k not in used:
                names.append(f"{letters[k]}rotation")
                columns.append((-1, 0.0))
        return names

    def emit(j, depth):
        ind = "\t" * depth
        off = P @ (pts[j.at] - (pts[at[j.parent]] if j.parent else np.zeros(3)))
        lines.append(f"{ind}{'ROOT' if j.parent is None else 'JOINT'} {j.at}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        if j.parent is None:
            names = ["Xposition", "Yposition", "Zposition"]
            columns.extend((-2 - k, 1.0) for k in range(3))   # file position k (from tx, ty, tz)
            names += rot_channels(j)
        else:
            names = rot_channels(j)
        lines.append(f"{ind}\tCHANNELS {len(names)} {' '.join(names)}")
        for c in children.get(j.name, []):
            emit(c, depth + 1)
        if j.name in ends:
            e = P @ ends[j.name]
            lines.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}",
                      f"{ind}\t}}"])
        lines.append(f"{ind}}}")

    emit(children[None][0], 0)
    F = pose.shape[0]
    file_pos = pose[:, :3] @ P.T                                # (F, 3) root translation, file axes
    table = np.zeros((F, len(columns)))
    for c, (src, sign) in enumerate(columns):
        if src <= -2:
            table[:, c] = file_pos[:, -2 - src]
        elif src >= 0:
            table[:, c] = sign * np.degrees(pose[:, src])
    lines += ["MOTION", f"Frames: {F}", f"Frame Time: {1.0 / fps:.8f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in table]
    return write_bytes(path, "\n".join(lines) + "\n")
