"""OpenSim TRC marker files, written as Pose2Sim's ``triangulation.make_trc`` writes them.

Header: ``PathFileType 4 (X/Y/Z) <name>``, then ``DataRate CameraRate NumFrames NumMarkers
Units OrigDataRate OrigDataStartFrame OrigNumFrames`` (Units ``m``), the marker names (the
17 joints) and ``X1 Y1 Z1 ...``; one tab-separated row per frame: ``Frame#``, ``Time`` (the
frame number over the rate, as Pose2Sim writes it), then the coordinates. The axes are
Pose2Sim's ``zup2yup``: TRC ``(X, Y, Z)`` = world ``(y, z, x)``, so Y is up. Unknown joints
are written as empty fields (as pandas writes NaN).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchtrack.checks import InputError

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
    path.write_text("\n".join(lines) + "\n")
    return path


def read_trc(path: str | Path) -> tuple[list[str], float, list[int], torch.Tensor]:
    """A TRC file -> marker names, DataRate, frame numbers and joints (F, J, 3) in world metres
    (z up, converted from the file's Units: m, cm or mm); NaN where a field is empty."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
        keys, values = lines[1].split("\t"), lines[2].split("\t")
        header = dict(zip(keys, values))
        scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}[header["Units"].strip()]
        names = [m.strip() for m in lines[3].split("\t")[2:] if m.strip()]
        frames, rows = [], []
        for line in lines[5:]:
            if not line.strip():
                continue
            cells = line.split("\t")
            frames.append(int(cells[0]))
            vals = [float(c) if c.strip() else np.nan for c in cells[2:2 + 3 * len(names)]]
            rows.append(vals + [np.nan] * (3 * len(names) - len(vals)))
        q = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(names), 3) * scale
        return names, float(header["DataRate"]), frames, torch.tensor(q[..., _TO_WORLD])
    except (OSError, IndexError, KeyError, ValueError) as e:
        raise InputError(f"{path}: not a readable TRC file ({type(e).__name__}: {e})") from None
