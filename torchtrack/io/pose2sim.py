"""Pose2Sim / anipose calibration TOML, read with ``tomllib``.

One table per camera: ``name``, ``size`` [w, h], ``matrix`` 3x3, ``distortions`` [k1, k2, p1,
p2] (a fifth, k3, is accepted), ``rotation`` (Rodrigues, world to camera), ``translation``,
``fisheye``; other tables (``metadata``, ``capture_volume``, ...) are ignored. Written the way
Pose2Sim's ``calibration.toml_write`` does (``[metadata]`` last).
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.easymocap import distortion5, image_size, make_cameras
from torchtrack.io.outputs import write_bytes

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def read_toml(path: str | Path, image_sizes: dict | None = None, dtype=torch.float32) -> Cameras:
    """The cameras of a calibration TOML (units and axes as in the file). ``image_sizes`` maps
    view -> (H, W) for cameras without ``size``."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read this calibration file ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not a valid TOML file ({e})") from None
    tables = [(k, v) for k, v in data.items() if isinstance(v, dict) and "matrix" in v]
    if not tables:
        raise InputError(f"{path}: no camera tables (with a 'matrix') in this TOML file")
    names, Ks, Ds, Rs, Ts, sizes = [], [], [], [], [], []
    for key, cam in tables:
        name = str(cam.get("name", key))
        try:
            if cam.get("fisheye", False):
                raise InputError(f"{path}: camera {name} is a fisheye calibration, which is not supported")
            K = np.asarray(cam["matrix"], dtype=np.float64)
            if K.shape != (3, 3):
                raise ValueError(f"matrix has shape {K.shape}, expected (3, 3)")
            rvec = np.asarray(cam["rotation"], dtype=np.float64).reshape(3)
            T = np.asarray(cam["translation"], dtype=np.float64).reshape(3)
            D = distortion5(cam.get("distortions", [0.0] * 4), path, f"{name}.distortions")
            if "size" in cam:
                w, h = cam["size"]
                size = image_size(path, name, h, w)
            else:
                size = tuple((image_sizes or {}).get(name, (0, 0)))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{path}: camera table [{key}] is incomplete or malformed "
                             f"({type(e).__name__}: {e})") from None
        names.append(name)
        Ks.append(K)
        Ds.append(D)
        Rs.append(cv2.Rodrigues(rvec.reshape(3, 1))[0])
        Ts.append(T)
        sizes.append(size)
    if len(set(names)) != len(names):
        raise InputError(f"{path}: camera names repeat ({', '.join(names)})")
    return make_cameras(names, Ks, Ds, Rs, Ts, sizes, dtype)


def write_toml(cams: Cameras, path: str | Path, scale: float = 1.0) -> Path:
    """Write a Pose2Sim calibration TOML; ``scale``: file units per metre (1000 for mm)."""
    f = lambda x: repr(float(x))
    lines = []
    for i, name in enumerate(cams.names):
        K = cams.K[i].double().cpu().numpy()
        d = cams.dist[i].double().cpu().numpy()
        d = d if d[4] != 0 else d[:4]
        r = cv2.Rodrigues(cams.R[i].double().cpu().numpy())[0].reshape(3)
        T = cams.T[i].double().cpu().numpy() * scale
        h, w = (int(s) for s in cams.sizes[i])
        lines += [f"[{name}]", f'name = "{name}"', f"size = [ {w}.0, {h}.0]",
                  f"matrix = [ [ {f(K[0, 0])}, 0.0, {f(K[0, 2])}], "
                  f"[ 0.0, {f(K[1, 1])}, {f(K[1, 2])}], [ 0.0, 0.0, 1.0]]",
                  "distortions = [ " + ", ".join(f(x) for x in d) + "]",
                  "rotation = [ " + ", ".join(f(x) for x in r) + "]",
                  "translation = [ " + ", ".join(f(x) for x in T) + "]", "fisheye = false", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    return write_bytes(path, "\n".join(lines))
