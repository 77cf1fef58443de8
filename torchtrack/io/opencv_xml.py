"""One OpenCV FileStorage file (XML or YAML) per camera: ``calib/<view>.xml``, the
file name being the view's name.

Keys: ``CameraMatrix`` 3x3, ``DistortionCoeffs`` (4, 5 or more values, OpenCV's order),
``Rotation`` or ``RotationValues`` (Rodrigues 3x1, or a 3x3 matrix), ``Translation`` or
``TranslationValues`` (3x1, in the calibration's unit, often millimetres); an optional image
size as ``ImageSize`` [w, h] or ``image_width``/``image_height``.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.easymocap import distortion5, image_size, make_cameras, open_storage, read_matrix, read_size
from torchtrack.io.outputs import file_storage, output_folder

SUFFIXES = (".xml", ".yml", ".yaml")


def camera_files(folder: str | Path) -> list[Path]:
    """The per-camera calibration files of a folder, sorted by view name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)


def _first(fs, path, keys, **kw):
    for k in keys[:-1]:
        m = read_matrix(fs, path, k, required=False, **kw)
        if m is not None:
            return m
    return read_matrix(fs, path, keys[-1], **kw)


def read_camera_files(files: list[Path], image_sizes: dict | None = None, dtype=torch.float32) -> Cameras:
    """The cameras of per-camera files (units and axes as in the files)."""
    if not files:
        raise InputError("no per-camera calibration files given")
    names, Ks, Ds, Rs, Ts, sizes = [], [], [], [], [], []
    for path in files:
        fs = open_storage(path)
        Ks.append(read_matrix(fs, path, "CameraMatrix", (3, 3)))
        Ds.append(distortion5(read_matrix(fs, path, "DistortionCoeffs"), path, "DistortionCoeffs"))
        rot = _first(fs, path, ("Rotation", "RotationValues"))
        if rot.size == 3:
            rot = cv2.Rodrigues(rot.reshape(3, 1))[0]
        elif rot.shape != (3, 3):
            raise InputError(f"{path}: Rotation has shape {rot.shape}, expected a Rodrigues 3x1 or a 3x3 matrix")
        Rs.append(rot)
        Ts.append(_first(fs, path, ("Translation", "TranslationValues"), size=3).reshape(3))
        size = read_matrix(fs, path, "ImageSize", required=False, size=2)
        if size is not None:
            sizes.append(image_size(path, path.stem, size.reshape(2)[1], size.reshape(2)[0]))
        else:
            sizes.append(read_size(fs, path, path.stem, "image_height", "image_width", image_sizes))
        names.append(path.stem)
    return make_cameras(names, Ks, Ds, Rs, Ts, sizes, dtype)


def write_camera_files(cams: Cameras, folder: str | Path, scale: float = 1.0, suffix: str = ".xml") -> list[Path]:
    """Write ``folder/<view><suffix>`` per camera; ``scale``: file units per metre (1000 for mm)."""
    folder = output_folder(folder)
    out = []
    for i, name in enumerate(cams.names):
        path = folder / f"{name}{suffix}"
        with file_storage(path) as fs:
            fs.write("CameraMatrix", cams.K[i].double().cpu().numpy())
            fs.write("DistortionCoeffs", cams.dist[i].double().cpu().numpy().reshape(1, 5))
            fs.write("Rotation", cv2.Rodrigues(cams.R[i].double().cpu().numpy())[0])
            fs.write("Translation", (cams.T[i].double().cpu().numpy() * scale).reshape(3, 1))
            fs.write("image_width", int(cams.sizes[i, 1]))
            fs.write("image_height", int(cams.sizes[i, 0]))
        out.append(path)
    return out
