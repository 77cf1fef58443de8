"""Bringing another tool's world frame to torchtrack's (``torchtrack.body.model``): metres, z up.

``unit``: the calibration's length unit, detected from the size of the rig (the median distance
of the camera centres from their centroid, or from the origin for one camera: more than 50 file
units means millimetres, since no rig spans 50 m and none 5 cm) or given. ``up``: the world axis
the cameras' up vectors point along on average (their image's -v direction, ``-R[1]``), detected
or given as ``+x -x +y -y +z -z``. The world is rotated by the smallest rotation taking that
axis to +z (180 degrees about x for -z, a floor checkerboard's z-down frame); a point ``X`` of
the file's world becomes ``W @ (s X)``, a camera ``(R, T)`` becomes ``(R W^T, s T)``.
"""
from __future__ import annotations

import logging

import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras

log = logging.getLogger(__name__)

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
_MM_ABOVE = 50.0


def detect_unit(cams: Cameras) -> str:
    """'m' or 'mm' from the spread of the camera centres (in the file's units)."""
    c = cams.centers.double().cpu().numpy()
    spread = float(np.median(np.linalg.norm(c - c.mean(0), axis=1))) if len(c) > 1 else float(np.linalg.norm(c[0]))
    return "mm" if spread > _MM_ABOVE else "m"


def detect_up(cams: Cameras) -> str:
    """The world axis (of ``AXES``) closest to the cameras' mean up vector."""
    up = -cams.R[:, 1, :].double().cpu().numpy().mean(0)
    norm = float(np.linalg.norm(up))
    k = int(np.argmax(np.abs(up)))
    axis = ("+" if up[k] > 0 else "-") + "xyz"[k]
    if norm < 1e-6 or abs(up[k]) / norm < 0.7:
        log.warning("the cameras' up vectors do not agree on a world axis (mean %s); taking %s as up (use --up)",
                    np.round(up, 2).tolist(), axis)
    return axis


def up_rotation(up: str) -> np.ndarray:
    """The rotation W (3, 3) with ``W @ axis(up) = +z``: the identity for +z, 180 degrees about x
    for -z, else 90 degrees about ``axis x z``."""
    if up not in AXES:
        raise InputError(f"--up {up!r}: expected one of {', '.join(AXES)}")
    a, z = np.asarray(AXES[up], float), np.array([0.0, 0.0, 1.0])
    if up == "+z":
        return np.eye(3)
    if up == "-z":
        return np.diag([1.0, -1.0, -1.0])
    k = np.cross(a, z)                                    # unit: a and z are orthogonal unit vectors
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + K + K @ K                         # Rodrigues' formula at 90 degrees


def to_torchtrack_world(cams: Cameras, unit: str | None = None, up: str | None = None, source="") -> Cameras:
    """The cameras in metres with z up: ``unit``/``up`` None are detected (and logged when they
    change anything)."""
    if unit is not None and unit not in UNITS:
        raise InputError(f"--unit {unit!r}: expected one of {', '.join(UNITS)}")
    unit_found, up_found = unit or detect_unit(cams), up or detect_up(cams)
    if unit is None and unit_found != "m":
        log.info("%s: camera distances are in %s (detected; --unit overrides)", source, unit_found)
    if up is None and up_found != "+z":
        log.info("%s: the world's up axis is %s (detected; --up overrides); rotating it to +z", source, up_found)
    W = torch.tensor(up_rotation(up_found), dtype=cams.R.dtype, device=cams.R.device)
    return Cameras(list(cams.names), cams.K, cams.dist, cams.R @ W.T, cams.T * UNITS[unit_found], cams.sizes)
