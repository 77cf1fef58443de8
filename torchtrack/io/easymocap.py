"""EasyMocap's formats: the calibration ``intri.yml``/``extri.yml`` (the native one) and
per-frame ``keypoints3d`` JSON (an export).

Calibration (OpenCV FileStorage YAML): ``names`` lists the views; ``intri.yml`` holds ``K_<v>``
(3x3), ``dist_<v>`` or ``D_<v>`` (1x5, k1 k2 p1 p2 k3), optional ``H_<v>``/``W_<v>``;
``extri.yml`` holds ``Rot_<v>`` (3x3) and/or ``R_<v>`` (Rodrigues 3x1) and ``T_<v>`` (3x1,
metres). Both ``R_`` and ``Rot_`` are written.

keypoints3d: one file per frame, ``DIR/000000.json`` ..., holding
``[{"id": 0, "keypoints3d": [[x, y, z, conf], ...]}]`` in world metres (the joints of
``JOINT_NAMES``, conf 1 where known, 0 and zeros where unknown).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.outputs import file_storage, output_folder, write_bytes


def open_storage(path) -> cv2.FileStorage:
    """An OpenCV FileStorage opened for reading; InputError naming the file if it is missing or
    unparsable (OpenCV raises cv2.error, or a SystemError from its Python binding, for those)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found" if not path.exists() else
                         f"{path}: is not a file (a calibration file is expected here)")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        raise _unreadable(path, e) from None
    if not fs.isOpened():
        raise InputError(f"{path}: not a readable OpenCV YAML/XML file")
    return fs


def _detail(e: Exception) -> str:
    """OpenCV's reason (the last line of a cv2.error; its Python binding's SystemError says none)."""
    return str(e).strip().splitlines()[-1] if isinstance(e, cv2.error) else "cannot be parsed"


def _unreadable(path, e: Exception) -> InputError:
    return InputError(f"{path}: not a readable OpenCV YAML/XML file ({_detail(e)})")


def node(fs, path, key):
    """The FileNode ``key`` of an open FileStorage; InputError naming the file where OpenCV fails
    on it (a file cut short, a value its parser refuses)."""
    try:
        return fs.getNode(key)
    except (cv2.error, SystemError) as e:
        raise _unreadable(path, e) from None


def read_matrix(fs, path, key, shape=None, required=True, size=None):
    """The matrix ``key`` of an open FileStorage as float64, checked against ``shape`` (or a
    number of values, ``size``); None when absent and not ``required``."""
    n = node(fs, path, key)
    try:
        m = None if n.empty() else n.mat()
    except (cv2.error, SystemError) as e:        # e.g. 'nan' in an XML <data>: not a plain number to OpenCV
        raise InputError(f"{path}: {key} is not a matrix of plain numbers ({_detail(e)})") from None
    if m is None:
        if required:
            raise InputError(f"{path}: missing matrix {key}")
        return None
    if shape is not None and m.shape != shape:
        raise InputError(f"{path}: {key} has shape {m.shape}, expected {shape}")
    if size is not None and m.size != size:
        raise InputError(f"{path}: {key} has {m.size} values, expected {size}")
    return m.astype(np.float64)


def image_size(path, camera: str, h, w) -> tuple[int, int]:
    """(H, W) from a file's height and width values; InputError unless both are positive
    integers."""
    try:
        hw = (float(h), float(w))
    except (TypeError, ValueError):
        hw = (math.nan, math.nan)
    if not all(math.isfinite(x) and x > 0 and x == int(x) for x in hw):
        raise InputError(f"{path}: camera {camera}'s image size is {w} x {h}; expected positive whole pixels")
    return int(hw[0]), int(hw[1])


def read_size(fs, path, camera: str, h_key: str, w_key: str, image_sizes: dict | None) -> tuple[int, int]:
    """A camera's (H, W) from the FileStorage keys ``h_key``/``w_key``, else from ``image_sizes``
    (the masks'), else (0, 0): unknown."""
    h, w = node(fs, path, h_key), node(fs, path, w_key)
    if not h.empty() and not w.empty():
        return image_size(path, camera, h.real(), w.real())
    return tuple((image_sizes or {}).get(camera, (0, 0)))


def distortion5(d: np.ndarray, path, key) -> np.ndarray:
    """OpenCV distortion coefficients -> the (k1, k2, p1, p2, k3) the cameras model (padded
    with zeros); InputError if higher-order terms are non-zero."""
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if d.size > 5 and np.any(d[5:] != 0):
        raise InputError(f"{path}: {key} has {d.size} coefficients; only (k1, k2, p1, p2, k3) are supported")
    return np.pad(d, (0, max(0, 5 - d.size)))[:5]


def read_easymocap(intri: str | Path, extri: str | Path, image_sizes: dict | None = None,
                   dtype=torch.float32) -> Cameras:
    """Read ``intri.yml`` and ``extri.yml``. ``image_sizes`` maps view -> (H, W) where the files
    have no ``H_``/``W_``. Raises InputError naming the file and the missing entry."""
    fi, fe = open_storage(intri), open_storage(extri)
    seq = node(fi, intri, "names")
    if seq.empty() or not seq.isSeq() or seq.size() == 0:
        raise InputError(f"{intri}: has no 'names' list of views")
    names = [seq.at(i).string() for i in range(seq.size())]
    if not all(names):
        raise InputError(f"{intri}: its 'names' list holds a value that is not a view name (a number?)")
    Ks, Ds, Rs, Ts, sizes = [], [], [], [], []
    for n in names:
        Ks.append(read_matrix(fi, intri, f"K_{n}", (3, 3)))
        d = read_matrix(fi, intri, f"dist_{n}", required=False)
        key = f"dist_{n}"
        if d is None:
            d, key = read_matrix(fi, intri, f"D_{n}"), f"D_{n}"
        Ds.append(distortion5(d, intri, key))
        rot = read_matrix(fe, extri, f"Rot_{n}", (3, 3), required=False)
        if rot is None:
            rot = cv2.Rodrigues(read_matrix(fe, extri, f"R_{n}", size=3).reshape(3, 1))[0]
        Rs.append(rot)
        Ts.append(read_matrix(fe, extri, f"T_{n}", size=3).reshape(3))
        sizes.append(read_size(fi, intri, n, f"H_{n}", f"W_{n}", image_sizes))
    return make_cameras(names, Ks, Ds, Rs, Ts, sizes, dtype)


def make_cameras(names, Ks, Ds, Rs, Ts, sizes, dtype=torch.float32) -> Cameras:
    """Cameras from per-view arrays: K (3, 3), dist (5,), R (3, 3), T (3,), size (H, W)."""
    t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype)
    return Cameras(list(names), t(Ks), t(Ds), t(Rs), t(Ts), torch.tensor(sizes, dtype=torch.int64).reshape(-1, 2))


def write_easymocap(cams: Cameras, intri: str | Path, extri: str | Path) -> None:
    """Write ``intri.yml``/``extri.yml`` with both ``R_`` (Rodrigues) and ``Rot_``, each
    replaced atomically (``io.outputs.file_storage``)."""
    with file_storage(intri) as fi, file_storage(extri) as fe:
        _write_easymocap(cams, fi, fe)


def _write_easymocap(cams: Cameras, fi: cv2.FileStorage, fe: cv2.FileStorage) -> None:
    for fs in (fi, fe):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for n in cams.names:
            fs.write("", n)
        fs.endWriteStruct()
    for i, n in enumerate(cams.names):
        fi.write(f"K_{n}", cams.K[i].double().cpu().numpy())
        fi.write(f"dist_{n}", cams.dist[i].double().cpu().numpy().reshape(1, 5))
        if int(cams.sizes[i].min()) > 0:                       # unknown sizes come from the masks
            fi.write(f"H_{n}", int(cams.sizes[i, 0]))
            fi.write(f"W_{n}", int(cams.sizes[i, 1]))
        R = cams.R[i].double().cpu().numpy()
        fe.write(f"R_{n}", cv2.Rodrigues(R)[0])
        fe.write(f"Rot_{n}", R)
        fe.write(f"T_{n}", cams.T[i].double().cpu().numpy().reshape(3, 1))


# ---- keypoints3d --------------------------------------------------------------------------

def write_keypoints3d(folder: str | Path, joints: torch.Tensor, first_frame: int = 0) -> Path:
    """One EasyMocap keypoints3d file per frame. joints: (F, J, 3) world metres, NaN where
    unknown -> ``folder/<first_frame + f:06d>.json``; returns the folder."""
    folder = output_folder(folder)
    for f, frame in enumerate(joints.double().cpu().numpy()):
        known = np.isfinite(frame).all(-1)
        rows = [[round(float(c), 6) for c in p] + [1.0] if k else [0.0, 0.0, 0.0, 0.0] for p, k in zip(frame, known)]
        write_bytes(folder / f"{first_frame + f:06d}.json", json.dumps([{"id": 0, "keypoints3d": rows}]))
    return folder


def read_keypoints3d(folder: str | Path, person: int = 0) -> tuple[list[int], torch.Tensor]:
    """The frames (file numbers) and joints (F, J, 3) of one person (``id``) in a keypoints3d
    folder; NaN where conf is 0."""
    folder = Path(folder)
    files = sorted(folder.glob("*.json"))
    if not files:
        raise InputError(f"{folder}: no keypoints3d *.json files")
    frames, out = [], []
    for path in files:
        try:
            people = {p["id"]: np.asarray(p["keypoints3d"], dtype=np.float64) for p in json.loads(path.read_text())}
            k = people[person]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise InputError(f"{path}: not an EasyMocap keypoints3d file ({type(e).__name__}: {e})") from None
        xyz = np.where(k[:, 3:4] > 0, k[:, :3], np.nan)
        frames.append(int(path.stem) if path.stem.isdigit() else len(frames))
        out.append(xyz)
    return frames, torch.tensor(np.stack(out))
