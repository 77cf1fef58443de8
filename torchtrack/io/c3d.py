"""C3D point files through the ``c3d`` package (the optional extra ``torchtrack[c3d]``; Pose2Sim
writes its C3D files with it too).

Points in metres (POINT:UNITS ``m``, float storage), in the world frame (z up, as C3D
labs are), one point per joint labelled with ``JOINT_NAMES``; unknown joints get residual -1
(C3D's "invalid" marker).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.io.outputs import replacing


def _c3d():
    try:
        import c3d
    except ImportError:
        raise InputError("--format c3d needs the c3d package: pip install 'torchtrack[c3d]'") from None
    return c3d


def write_c3d(path: str | Path, joints: torch.Tensor, names: list[str], fps: float, first_frame: int = 0) -> Path:
    """joints: (F, J, 3) world metres, NaN where unknown -> ``path``."""
    c3d = _c3d()
    path = Path(path)
    q = joints.double().cpu().numpy()
    writer = c3d.Writer(point_rate=float(fps), analog_rate=0.0, point_scale=-1.0, point_units="m   ")
    writer.set_point_labels([n.ljust(4) for n in names])
    writer.set_screen_axis(X="+X", Y="+Z")
    for frame in q:
        known = np.isfinite(frame).all(-1)
        points = np.zeros((len(names), 5), np.float32)
        points[:, :3] = np.where(known[:, None], frame, 0.0)
        points[:, 3] = np.where(known, 0.0, -1.0)
        writer.add_frames([(points, np.zeros((0, 0), np.float32))])
    writer.set_start_frame(first_frame + 1)                     # C3D frames count from 1
    with replacing(path) as tmp, open(tmp, "wb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)             # "no analog data": there is none
        writer.write(f)
    return path


def read_c3d(path: str | Path) -> tuple[list[str], float, torch.Tensor]:
    """A C3D file -> point labels, rate and points (F, J, 3) in metres, NaN where invalid."""
    c3d = _c3d()
    path = Path(path)
    with open(path, "rb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)             # as above
        try:
            reader = c3d.Reader(f)
            unit = reader.get("POINT:UNITS").string_value.strip().lower()
            scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}[unit]
            labels = [s.strip() for s in reader.point_labels]
            frames = [points.copy() for _, points, _ in reader.read_frames()]
        except (ValueError, KeyError, AttributeError, EOFError, IndexError) as e:
            raise InputError(f"{path}: not a readable C3D file ({type(e).__name__}: {e})") from None
    q = np.stack(frames)                                        # (F, J, 5): x y z residual cameras
    xyz = np.where(q[..., 3:4] < 0, np.nan, q[..., :3].astype(np.float64) * scale)
    return labels, float(reader.point_rate), torch.tensor(xyz)
