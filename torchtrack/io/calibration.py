"""File formats of other tools around ``Cameras`` and ``Track``; none knows about the
tracker.

Calibration: ``easymocap`` (``intri.yml``/``extri.yml``, the native format), ``pose2sim``
(Pose2Sim/anipose ``calib.toml``), ``opencv_xml`` (``calib/<view>.xml`` per camera), brought to
torchtrack's world (metres, z up) by ``world``. Tracks: ``trc`` (OpenSim, as Pose2Sim writes
it), ``c3d``, ``easymocap`` keypoints3d JSON; BVH lives in ``torchtrack.io.bvh``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io import easymocap, opencv_xml, pose2sim
from torchtrack.io.camera_checks import check_cameras
from torchtrack.io.world import to_torchtrack_world

KINDS = "intri.yml/extri.yml, calib.toml (or one *.toml), or calib/<view>.xml|yml"


@dataclass
class Calibration:
    """Cameras read from ``source`` (a file, or the calib/ folder) of format ``kind``
    ('easymocap', 'pose2sim' or 'opencv')."""
    cameras: Cameras
    source: Path
    kind: str


def find_calibration(path: str | Path, strict: bool = False) -> tuple[str, Path] | None:
    """(kind, source) of the calibration a folder holds, or that a file is; None if none.

    A folder: intri.yml + extri.yml, else calib.toml, else calib/ with per-camera files; unless
    ``strict`` (a parent folder searched for a calibration), also its only *.toml or per-camera
    files in the folder itself."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() == ".toml":
            return "pose2sim", path
        if path.name in ("intri.yml", "extri.yml"):
            return "easymocap", path.with_name("intri.yml")
        if path.suffix.lower() in opencv_xml.SUFFIXES:
            return "opencv", path
        return None
    if not path.is_dir():
        return None
    if (path / "intri.yml").exists() or (path / "extri.yml").exists():    # the reader names one missing
        return "easymocap", path / "intri.yml"
    if (path / "calib.toml").is_file():
        return "pose2sim", path / "calib.toml"
    tomls = sorted(path.glob("*.toml"))
    if not strict and len(tomls) == 1:
        return "pose2sim", tomls[0]
    for d in (path / "calib",) if strict else (path / "calib", path):
        if d.is_dir() and opencv_xml.camera_files(d):
            return "opencv", d
    return None


def read_calibration(path: str | Path, unit: str | None = None, up: str | None = None,
                     image_sizes: dict | None = None, dtype=torch.float32, detect: bool | None = None,
                     strict: bool = False) -> Calibration:
    """The calibration of a folder or file (``find_calibration``) in torchtrack's world, every
    camera checked (``io.camera_checks``).

    unit, up: the file's length unit and up axis (None: detected when ``detect``, else metres and
    +z; ``detect`` None: for the other tools' formats, not for the native intri/extri.yml);
    image_sizes: view -> (H, W) for cameras whose file gives no size;  strict: as for
    ``find_calibration``."""
    found = find_calibration(path, strict)
    if found is None:
        raise InputError(f"{path}: no calibration found ({KINDS})")
    kind, source = found
    detect = kind != "easymocap" if detect is None else detect
    if kind == "easymocap":
        extri = source.with_name("extri.yml")
        cams = easymocap.read_easymocap(source, extri, image_sizes, torch.float64)
        intrinsics, extrinsics = [source] * len(cams), [extri] * len(cams)
    elif kind == "pose2sim":
        cams = pose2sim.read_toml(source, image_sizes, torch.float64)
        intrinsics = extrinsics = [source] * len(cams)
    else:
        files = opencv_xml.camera_files(source) if source.is_dir() else [source]
        cams = opencv_xml.read_camera_files(files, image_sizes, torch.float64)
        intrinsics = extrinsics = files
    check_cameras(cams, intrinsics, extrinsics)
    if detect or unit or up:
        cams = to_torchtrack_world(cams, unit or (None if detect else "m"), up or (None if detect else "+z"), source)
    return Calibration(cams.to(dtype=dtype), source, kind)
