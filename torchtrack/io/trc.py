"""OpenSim TRC marker files, written as Pose2Sim's ``triangulation.make_trc`` writes them.

Header: ``PathFileType 4 (X/Y/Z) <name>``, then ``DataRate CameraRate NumFrames NumMarkers
Units OrigDataRate OrigDataStartFrame OrigNumFrames`` (Units ``m``), the marker names (the
17 joints) and ``X1 Y1 Z1 ...``; one tab-separated row per frame: ``Frame#``, ``Time`` (the
frame number over the rate, as Pose2Sim writes it), then the coordinates. The axes are
Pose2Sim's ``zup2yup``: TRC ``(X, Y, Z)`` = world ``(y, z, x)``, so Y is up. Unknown joints
are written as empty fields (as pandas writes NaN).

``read_reference`` reads another tool's keypoints (Pose2Sim, OpenCap, a mocap marker set) as a
reference for a track: marker names mapped to the 17 joints of ``JOINT_NAMES``, the file's up
axis detected, the units from the header. The package index's ``trc-data-reader`` (a test
dependency here) splits rows on whitespace, so the empty fields of a missing marker shift the
columns after them; these files are read here, cell by cell.
"""
from __future__ import annotations

import contextlib
import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchtrack.body.model import JOINT_NAMES
from torchtrack.checks import InputError
from torchtrack.io.outputs import write_bytes

log = logging.getLogger(__name__)

_TO_TRC = [1, 2, 0]        # TRC X, Y, Z <- world y, z, x
_TO_WORLD = [2, 0, 1]      # world x, y, z <- TRC Z, X, Y


def write_trc(path: str | Path, joints: torch.Tensor, names: list[str], fps: float, first_frame: int = 0) -> Path:
    """joints: (F, J, 3) world metres (z up), NaN where unknown -> ``path``."""
    path = Path(path)
    q = joints.double().cpu().numpy()[..., _TO_TRC]
    F, J = q.shape[:2]
    rate = f"{fps:g}"
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             "\t".join([rate, rate, str(F), str(J), "m", rate, str(first_frame), str(F)]),
             "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t\t",
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(J)) + "\t"]
    for f in range(F):
        n = first_frame + f
        cells = ["" if not np.isfinite(x) else f"{x:.6f}" for x in q[f].reshape(-1)]
        lines.append("\t".join([str(n), f"{n / fps:.6f}", *cells]))
    write_bytes(path, "\n".join(lines) + "\n")
    return path


def read_trc(path: str | Path) -> tuple[list[str], float, list[int], torch.Tensor]:
    """A TRC file -> marker names, DataRate, frame numbers and joints (F, J, 3) in world metres
    (z up, converted from the file's Units: m, cm or mm, and from Pose2Sim's Y-up axes); NaN
    where a field is empty."""
    table = _read_table(Path(path))
    return table.names, table.rate, table.frames, torch.tensor(table.points[..., _TO_WORLD])


@dataclass
class _Table:
    """A TRC file's content: points (F, M, 3) in the file's axes, metres, NaN where empty."""
    names: list[str]
    rate: float
    units: str
    frames: list[int]
    points: np.ndarray


_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _read_table(path: Path) -> _Table:
    try:
        lines = path.read_text().splitlines()
        keys, values = lines[1].split("\t"), lines[2].split("\t")
        header = {k.strip(): v.strip() for k, v in zip(keys, values)}
        units = header["Units"]
        if units not in _SCALE:
            raise InputError(f"{path}: Units {units!r} unknown (expected m, cm or mm)")
        names = [m.strip() for m in lines[3].split("\t")[2:] if m.strip()]
        frames, rows = [], []
        for line in lines[5:]:
            if not line.strip():
                continue
            cells = line.split("\t")
            frames.append(int(float(cells[0])))
            vals = [float(c) if c.strip() else np.nan for c in cells[2:2 + 3 * len(names)]]
            rows.append(vals + [np.nan] * (3 * len(names) - len(vals)))
        q = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(names), 3) * _SCALE[units]
        return _Table(names, float(header["DataRate"]), units, frames, q)
    except (OSError, IndexError, KeyError, ValueError) as e:
        raise InputError(f"{path}: not a readable TRC file ({type(e).__name__}: {e})") from None


# ---- another tool's keypoints as a reference: names mapped to JOINT_NAMES, axes detected

#: Per joint without its side, the marker names (lower case, letters and digits only, side and
#: OpenCap's ``_study`` taken off) that give it, best first; a tuple of several is averaged
#: (OpenCap's lateral and medial markers around a joint centre). BODY_25B / HALPE / OpenPose,
#: OpenCap, MediaPipe, Plug-in Gait and torchtrack's own names.
_SIDED = {
    "hip": [("hjc",), ("hip",)],
    "knee": [("kjc",), ("knee", "mknee"), ("knee",), ("kne",)],
    "ankle": [("ajc",), ("ankle", "mankle"), ("ankle",), ("ank",)],
    "toe": [("bigtoe", "smalltoe"), ("bigtoe",), ("toe",), ("footindex",)],
    "shoulder": [("sjc",), ("shoulder",), ("sho",)],
    "elbow": [("ejc",), ("lelbow", "melbow"), ("elbow",), ("elb",)],
    "wrist": [("wjc",), ("lwrist", "mwrist"), ("wra", "wrb"), ("wrist",)],
}
#: Joints without a side. torchtrack's ``head`` is the head's centre: the four head markers of
#: Plug-in Gait or the ears' midpoint give it; BODY_25B's and HALPE's ``Head`` is the top of the
#: head, about the head's height above it. ``pelvis``, between the hips, is their midpoint where
#: no marker names it.
_UNSIDED = {
    "pelvis": [("pelvis",), ("midhip",), ("hip",), ("hips",)],
    "neck": [("neck",)],
    "head": [("lfhd", "rfhd", "lbhd", "rbhd"), ("lear", "rear"), ("head",)],
}
_SIDES = {"l": ("l", "left"), "r": ("r", "right")}


def _normalize(name: str) -> str:
    key = re.sub(r"[^a-z0-9]", "", name.lower())
    return key[:-5] if key.endswith("study") and len(key) > 5 else key


def _candidates(joint: str) -> list[list[tuple[str, ...]]]:
    """Per alternative of one of ``JOINT_NAMES``, the normalized names of its markers, each with
    the spellings of its side (prefix or suffix)."""
    if joint in _UNSIDED:
        return [[(m,) for m in alt] for alt in _UNSIDED[joint]]
    side, base = joint.split("_", 1)
    return [[tuple([p + m for p in _SIDES[side]] + [m + p for p in _SIDES[side]]) for m in alt]
            for alt in _SIDED[base]]


def map_markers(names: list[str]) -> dict[str, tuple[int, ...]]:
    """Which markers give each of ``JOINT_NAMES``: joint -> indices into ``names`` to average
    (joints no marker gives are left out)."""
    index = {}
    for i, n in enumerate(names):
        index.setdefault(_normalize(n), i)
    out = {}
    for joint in JOINT_NAMES:
        for alt in _candidates(joint):
            found = [next((index[s] for s in spellings if s in index), None) for spellings in alt]
            if all(i is not None for i in found):
                out[joint] = tuple(found)
                break
    if "pelvis" not in out and "l_hip" in out and "r_hip" in out:
        out["pelvis"] = out["l_hip"] + out["r_hip"]
    return out


def axes_to_world(up: str) -> np.ndarray:
    """The rotation W (3, 3), world = W @ file, of a file whose up axis is ``up`` (``+x -x +y -y
    +z -z``): the file's axes cyclically shifted so that the up axis becomes z (for +y, Pose2Sim's
    ``zup2yup`` undone: world x, y, z = TRC Z, X, Y; for +z, none), and for a down axis also
    turned 180 degrees about x. The horizontal axes cannot be told from the keypoints: a file
    from the sequence's calibration in another convention needs its own rotation."""
    if up not in ("+x", "-x", "+y", "-y", "+z", "-z"):
        raise InputError(f"--up {up!r}: expected one of +x -x +y -y +z -z")
    a = "xyz".index(up[1])
    W = np.zeros((3, 3))
    for i in range(3):
        W[i, (a + 1 + i) % 3] = 1.0
    return W if up[0] == "+" else np.diag([1.0, -1.0, -1.0]) @ W


@contextlib.contextmanager
def _all_nan_quiet():
    """numpy's warnings of means over NaN alone silenced: those give NaN, which is handled."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def detect_up(joints: np.ndarray) -> str | None:
    """The file axis along which the head (else the neck, the shoulders) lies above the ankles
    (else the toes, the knees) most on average. joints: (F, 17, 3) file axes -> "+y" ..., None
    when neither end is known."""
    def mean_of(*names):
        for group in names:
            pts = joints[:, [JOINT_NAMES.index(n) for n in group]]
            if np.isfinite(pts).all(-1).any():
                return np.nanmean(pts, axis=1)
        return None
    with _all_nan_quiet():
        top = mean_of(["head"], ["neck"], ["l_shoulder", "r_shoulder"])
        bottom = mean_of(["l_ankle", "r_ankle"], ["l_toe", "r_toe"], ["l_knee", "r_knee"])
        if top is None or bottom is None:
            return None
        d = np.nanmean(top - bottom, axis=0)
    if not np.isfinite(d).all():
        return None
    k = int(np.argmax(np.abs(d)))
    if abs(d[k]) < 0.7 * np.linalg.norm(d):
        log.warning("the reference's head-to-ankles direction %s lies along no axis; taking %s as up (--up "
                    "overrides)", np.round(d, 2).tolist(), ("+" if d[k] > 0 else "-") + "xyz"[k])
    return ("+" if d[k] > 0 else "-") + "xyz"[k]


@dataclass
class Reference:
    """Another tool's 3D keypoints in torchtrack's terms.

    joints: (F, 17, 3) world metres (z up) in ``JOINT_NAMES`` order, NaN where unknown; row k is
    sequence frame ``start + k``;  markers: joint -> the file's marker names it comes from (several:
    their mean);  unmapped: joints no marker gives;  unused: the file's markers no joint takes;
    up: the file's up axis and whether it was detected;  units: the file's;  rate: its DataRate"""
    path: Path
    joints: torch.Tensor
    markers: dict
    unmapped: list
    unused: list
    up: str
    up_detected: bool
    units: str
    rate: float
    start: int = 0
    frames: list = field(default_factory=list)


def read_reference(path: str | Path, up: str | None = None, start: int = 0) -> Reference:
    """A TRC file of another tool's keypoints (Pose2Sim, OpenCap, mocap markers) as a reference:
    its markers mapped to ``JOINT_NAMES`` (``map_markers``), its up axis detected (``detect_up``)
    unless given (``+y`` ...) and rotated to z (``axes_to_world``), in metres from its Units.
    Row k is sequence frame ``start + k`` whatever its ``Frame#`` says (Pose2Sim counts from 1).
    InputError, naming the file, when no marker maps to a joint."""
    path = Path(path)
    table = _read_table(path)
    mapping = map_markers(table.names)
    if not mapping:
        raise InputError(f"{path}: none of its markers ({', '.join(table.names[:8])}"
                         f"{', ...' if len(table.names) > 8 else ''}) names one of torchtrack's joints")
    F = table.points.shape[0]
    joints = np.full((F, len(JOINT_NAMES), 3), np.nan)
    with _all_nan_quiet():
        for j, joint in enumerate(JOINT_NAMES):
            if joint in mapping:
                joints[:, j] = table.points[:, list(mapping[joint])].mean(axis=1)   # NaN if any is
    found = detect_up(joints) if up is None else None
    if up is None and found is None:
        log.warning("%s: no head and ankles to detect the up axis from; taking +y (OpenSim's; --up overrides)", path)
    axis = up or found or "+y"
    world = joints @ axes_to_world(axis).T
    used = {i for idx in mapping.values() for i in idx}
    markers = {j: "+".join(table.names[i] for i in idx) for j, idx in mapping.items()}
    return Reference(path, torch.tensor(world), markers, [j for j in JOINT_NAMES if j not in mapping],
                     [n for i, n in enumerate(table.names) if i not in used], axis, up is None and found is not None,
                     table.units, table.rate, start, table.frames)
