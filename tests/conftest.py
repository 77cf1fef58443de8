"""Shared fixtures: dtype parametrization, the ../shared data folder, dev_walk1, synthetic cameras.

``../shared`` (beside the repository) holds the development data; tests that need it skip
cleanly when it is absent (it is never copied into the repository).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.geometry.camera import Cameras

SHARED = Path(__file__).resolve().parents[1].parent / "shared"

# The tests use small tensors, where intra-op threads only add synchronisation (and, on a busy
# machine, slow some tests down many times over). One thread keeps the suite fast and its timing stable.
torch.set_num_threads(1)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(scope="session")
def shared() -> Path:
    """The ``../shared`` folder beside the repository (skips when absent)."""
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent")
    return SHARED


@pytest.fixture(scope="session")
def dev_seq(shared):
    """The dev_walk1 sequence of ../shared (skips when absent)."""
    from torchtrack.io.sequence import Sequence

    path = shared / "sequences" / "dev_walk1"
    if not path.is_dir():
        pytest.skip(f"{path} is absent")
    return Sequence.open(path)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV extrinsics (R, T) of a camera at ``eye`` looking at ``target`` (z up world)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def ring_cameras(azimuths_deg=(90.0, -90.0, 30.0), distance=4.0, height=1.0, target=(0.0, 0.0, 0.9),
                 focal=800.0, size=(480, 640), dist=(0.0, 0.0, 0.0, 0.0, 0.0), dtype=torch.float64) -> Cameras:
    """Cameras on a horizontal circle around ``target``; azimuth 0 is on the +x axis (in front of
    the subject), 90 on +y (its left). focal / distance = pixels per metre at the subject."""
    H, W = size
    Ks, Rs, Ts = [], [], []
    for az in azimuths_deg:
        a = math.radians(az)
        eye = (target[0] + distance * math.cos(a), target[1] + distance * math.sin(a), height)
        R, T = look_at(eye, target)
        Ks.append([[focal, 0.0, (W - 1) / 2], [0.0, focal * 1.01, (H - 1) / 2], [0.0, 0.0, 1.0]])
        Rs.append(R)
        Ts.append(T)
    V = len(azimuths_deg)
    t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype)
    return Cameras([f"c{i}" for i in range(V)], t(Ks), t([dist] * V), t(Rs), t(Ts),
                   torch.tensor([[H, W]] * V, dtype=torch.int64))


@pytest.fixture(scope="session")
def make_cameras():
    """The ``ring_cameras`` factory, for tests that need synthetic calibrated views."""
    return ring_cameras
