"""Issue 26: the project's own fuzz of every command. A table of corruptions (files cut short,
NaN/inf/zero/negative values, wrong types and shapes, missing files, unwritable and odd output
paths, a second run on one output folder) applied to the files each command reads and writes,
each run through ``main`` in this process on a tiny synthetic sequence. Every case must end in
exit 2 with exactly one stderr line naming the file (or option) at fault, or in a sane success:
never exit 1, never a traceback."""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import cv2
import numpy as np
import pytest
import torch

from torchtrack.commands.cli import main
from torchtrack.io.easymocap import read_easymocap
from torchtrack.io.opencv_xml import write_camera_files
from torchtrack.io.outputs import claim_folder
from torchtrack.io.pose2sim import write_toml
from torchtrack.io.track import read_track
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr13"]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """base/seq (3 frames x 3 views), base/track (its first 2 frames tracked), base/calib.toml and
    base/xml/<view>.xml (the same cameras as Pose2Sim and OpenCV files)."""
    root = tmp_path_factory.mktemp("fuzz")
    seq = synthesize(root / "seq", frames=3, views=VIEWS, noise=0.5, seed=3)
    assert main(["track", str(seq), "--out", str(root / "track"), "--init", "groundtruth", "--frames", "0:2",
                 "--quiet"]) == 0
    cams = read_easymocap(seq / "intri.yml", seq / "extri.yml", dtype=torch.float64)
    write_toml(cams, root / "calib.toml")
    write_camera_files(cams, root / "xml")
    return root


# ---- file helpers ------------------------------------------------------------------------

def copy(base: Path, tmp: Path, name: str = "seq") -> Path:
    return Path(shutil.copytree(base / name, tmp / name))


def cut(path: Path, at: int | float) -> Path:
    """``path`` cut to ``at`` bytes (a float: that fraction of it)."""
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * at) if isinstance(at, float) else at])
    return path


def cut_inside(path: Path, marker: str, offset: int) -> Path:
    """``path`` cut ``offset`` bytes after the start of ``marker`` (e.g. inside an !!opencv-matrix tag)."""
    data = path.read_bytes()
    return cut(path, data.index(marker.encode()) + offset)


def load_storage(path: Path) -> dict:
    """Every top-level entry of an OpenCV FileStorage: a list of names, a matrix or a number."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    out = {}
    for key in fs.root().keys():
        node = fs.getNode(key)
        out[key] = ([node.at(i).string() for i in range(node.size())] if node.isSeq() else
                    node.real() if node.isReal() or node.isInt() else node.mat())
    fs.release()
    return out


def save_storage(path: Path, data: dict) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in data.items():
        if isinstance(value, list):
            fs.startWriteStruct(key, cv2.FileNode_SEQ)
            for v in value:
                fs.write("", v)
            fs.endWriteStruct()
        else:
            fs.write(key, value)
    fs.release()


def edit(path: Path, key: str, fn: Callable) -> Path:
    """Replace entry ``key`` of a FileStorage file by ``fn(value)`` (None: remove it)."""
    data = load_storage(path)
    value = fn(data.get(key))
    if value is None:
        data.pop(key, None)
    else:
        data[key] = value
    if key.startswith("Rot_"):
        data.pop("R_" + key[4:], None)              # the reader takes Rot_ first; no Rodrigues to fall back on
    save_storage(path, data)
    return path


def set_at(index, value):
    def fn(m):
        m = np.array(m, dtype=np.float64)
        m[index] = value
        return m
    return fn


def edit_json(path: Path, fn: Callable) -> Path:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))
    return path


def track_argv(seq: Path, out: Path, *extra) -> list[str]:
    return ["track", str(seq), "--out", str(out), "--init", "groundtruth", "--frames", "0:1", *extra]


# ---- the cases ---------------------------------------------------------------------------

@dataclass
class Case:
    """``build(base, tmp, env)`` -> (argv, expect): expect a str, which the one stderr line of an
    exit-2 run must contain, or a callable checking a successful run's outputs; ``env.mp`` a
    monkeypatch, ``env.stack`` an ExitStack closed after the run."""
    name: str
    build: Callable


CASES: list[Case] = []


def case(name: str):
    def register(fn):
        CASES.append(Case(name, fn))
        return fn
    return register


def calib_case(name: str, file: str, key: str, fn: Callable, needle: str, command: str = "track"):
    """A corrupted entry of the sequence's intri.yml / extri.yml, read by ``command``."""
    def build(base, tmp, env):
        seq = copy(base, tmp)
        edit(seq / file, key, fn)
        argv = {"track": track_argv(seq, tmp / "o"), "check": ["calib", "check", str(seq), "--frames", "1"],
                "convert": ["calib", "convert", str(seq), "--out", str(tmp / "o")]}[command]
        return argv, needle
    CASES.append(Case(name, build))


nan, inf = float("nan"), float("inf")
# issue 26 causes #5 (NaN, inf, zero focal lengths; calib convert wrote them) and #8 (negative focal, a rotation
# not orthonormal or reflected, a camera facing away, absurd distortion: tracked silently before)
for label, value in (("nan", nan), ("inf", inf), ("zero", 0.0), ("negative", -800.0)):
    calib_case(f"intri_fx_{label}", "intri.yml", "K_vr05", set_at((0, 0), value), "intri.yml: camera vr05")
calib_case("intri_fy_nan_convert", "intri.yml", "K_vr13", set_at((1, 1), nan), "intri.yml: camera vr13",
           "convert")
calib_case("intri_K_last_row", "intri.yml", "K_vr03", set_at((2, 2), 0.0), "intri.yml: camera vr03")
calib_case("intri_K_shape", "intri.yml", "K_vr03", lambda m: np.eye(2), "K_vr03 has shape")
calib_case("intri_K_missing", "intri.yml", "K_vr05", lambda m: None, "missing matrix K_vr05")
calib_case("intri_names_missing", "intri.yml", "names", lambda m: None, "names")
calib_case("intri_name_twice", "intri.yml", "names", lambda m: ["vr03", "vr03", "vr13"], "listed more than once")
calib_case("extri_T_far", "extri.yml", "T_vr13", set_at((0, 0), 1e300), "translation reaches")
calib_case("intri_dist_absurd", "intri.yml", "dist_vr05", set_at((0, 0), 100.0), "radial distortion")
calib_case("intri_dist_negative", "intri.yml", "dist_vr05", set_at((0, 0), -5.0), "radial distortion")
calib_case("intri_dist_nan", "intri.yml", "dist_vr13", set_at((0, 1), nan), "intri.yml: camera vr13")
calib_case("intri_dist_tangential", "intri.yml", "dist_vr13", set_at((0, 2), 0.5), "tangential")
calib_case("intri_dist_extra_terms", "intri.yml", "dist_vr03", lambda m: np.ones((1, 8)), "coefficients")
calib_case("intri_height_negative", "intri.yml", "H_vr05", lambda v: -486, "image size")
calib_case("intri_height_fraction", "intri.yml", "H_vr05", lambda v: 486.5, "image size")
calib_case("intri_width_wrong", "intri.yml", "W_vr05", lambda v: 320, "differs from its masks")
calib_case("extri_rot_zero", "extri.yml", "Rot_vr05", lambda m: np.zeros((3, 3)), "extri.yml: camera vr05")
calib_case("extri_rot_scaled", "extri.yml", "Rot_vr05", lambda m: 1.1 * m, "not orthonormal")
calib_case("extri_rot_reflected", "extri.yml", "Rot_vr13", lambda m: -m, "reflection")
calib_case("extri_rot_nan_check", "extri.yml", "Rot_vr03", set_at((1, 1), nan), "extri.yml: camera vr03",
           "check")
calib_case("extri_T_inf", "extri.yml", "T_vr13", set_at((2, 0), inf), "extri.yml: camera vr13")
calib_case("extri_T_missing", "extri.yml", "T_vr13", lambda m: None, "missing matrix T_vr13")
calib_case("extri_T_shape", "extri.yml", "T_vr13", lambda m: np.zeros((2, 1)), "T_vr13 has 2 values")


# issue 26 cause #4: an OpenCV YAML cut short (inside an !!opencv-matrix tag): a cv2 assertion as internal error
def _cut_yml(name: str, file: str, marker: str, offset: int, command: str = "track"):
    def build(base, tmp, env):
        seq = copy(base, tmp)
        cut_inside(seq / file, marker, offset)
        argv = track_argv(seq, tmp / "o") if command == "track" else ["calib", command, str(seq), "--out",
                                                                      str(tmp / "o")]
        return argv, file
    CASES.append(Case(name, build))


for n, (marker, offset) in enumerate((("K_vr05: !!opencv-matrix", 11), ("K_vr05: !!opencv-matrix", 23),
                                      ("K_vr05: !!opencv-matrix", 40), ("dist_vr13", 60), ("names", 9),
                                      ("names", 0))):
    _cut_yml(f"intri_cut_{n}", "intri.yml", marker, offset)
_cut_yml("extri_cut_in_tag", "extri.yml", "Rot_vr05: !!opencv-matrix", 14)
_cut_yml("extri_cut_in_tag_convert", "extri.yml", "T_vr03: !!opencv-matrix", 12, "convert")


@case("extri_camera_facing_away")
def _(base, tmp, env):
    """vr05 turned 180 degrees about its own vertical axis, where it stands: it looks away."""
    seq = copy(base, tmp)
    turn = np.diag([-1.0, 1.0, -1.0])
    edit(seq / "extri.yml", "Rot_vr05", lambda R: turn @ R)
    edit(seq / "extri.yml", "T_vr05", lambda T: turn @ T)
    return track_argv(seq, tmp / "o"), "extri.yml: camera vr05 faces away"


@case("intri_is_binary")
def _(base, tmp, env):
    seq = copy(base, tmp)
    (seq / "intri.yml").write_bytes(bytes(range(256)) * 4)
    return track_argv(seq, tmp / "o"), "intri.yml"


@case("intri_is_a_folder")
def _(base, tmp, env):
    seq = copy(base, tmp)
    (seq / "intri.yml").unlink()
    (seq / "intri.yml").mkdir()
    return track_argv(seq, tmp / "o"), "intri.yml: is not a file"


# Pose2Sim TOML and OpenCV XML, through calib convert
def toml_case(name: str, old: str, new: str, needle: str):
    def build(base, tmp, env):
        text = (base / "calib.toml").read_text()
        assert old in text, old
        (tmp / "calib.toml").write_text(text.replace(old, new, 1))
        return ["calib", "convert", str(tmp / "calib.toml"), "--out", str(tmp / "o")], needle
    CASES.append(Case(name, build))


toml_case("toml_matrix_nan", "matrix = [ [ ", "matrix = [ [ nan, 0.0, 1.0], [ 0.0, 1.0, 1.0], [ 0.0, 0.0, 1.0]]\n"
          "old_matrix = [ [ ", "calib.toml: camera vr03")
toml_case("toml_size_negative", "size = [ 640.0, 486.0]", "size = [ -640.0, 486.0]", "image size")
toml_case("toml_size_text", "size = [ 640.0, 486.0]", 'size = [ "wide", 486.0]', "image size")
toml_case("toml_size_one_value", "size = [ 640.0, 486.0]", "size = [ 640.0 ]", "calib.toml")
toml_case("toml_rotation_short", "rotation = [ ", "rotation = [ 0.1 ]\nold_rotation = [ ", "calib.toml")
toml_case("toml_rotation_inf", "rotation = [ ", "rotation = [ inf, 0.0, 0.0]\nold_rotation = [ ",
          "calib.toml: camera vr03")
toml_case("toml_translation_text", "translation = [ ", 'translation = "far"\nold_translation = [ ', "calib.toml")
toml_case("toml_fisheye", "fisheye = false", "fisheye = true", "fisheye")
toml_case("toml_cut", "[vr05]", "[vr05", "not a valid TOML")
toml_case("toml_distortion_absurd", "distortions = [ ", "distortions = [ 50.0, 0.0, 0.0, 0.0]\nold_d = [ ",
          "radial distortion")


def xml_case(name: str, fn: Callable[[str], str], needle: str):
    def build(base, tmp, env):
        folder = Path(shutil.copytree(base / "xml", tmp / "calib"))
        path = folder / "vr05.xml"
        path.write_text(fn(path.read_text()))
        return ["calib", "convert", str(folder), "--out", str(tmp / "o")], needle
    CASES.append(Case(name, build))


def _first_data(text: str, value: str) -> str:   # issue 26 cause #4: 'nan' in an XML <data>
    start = text.index("<data>") + len("<data>")
    return text[:start] + value + " " + text[start:].split(None, 1)[1]


xml_case("xml_data_nan", lambda t: _first_data(t, "nan"), "vr05.xml")
xml_case("xml_data_word", lambda t: _first_data(t, "abc"), "vr05.xml")
xml_case("xml_cut", lambda t: t[:len(t) // 2], "vr05.xml")
xml_case("xml_focal_zero", lambda t: _first_data(t, "0."), "vr05.xml: camera vr05")
xml_case("xml_width_negative", lambda t: t.replace("<image_width>640", "<image_width>-640"), "image size")
xml_case("xml_no_rotation", lambda t: t.replace("Rotation", "Rot"), "Rotation")


# masks and groundtruth.json
def mask_case(name: str, frame: int, damage: Callable[[Path], None], expect):
    def build(base, tmp, env):
        seq = copy(base, tmp)
        damage(seq / "masks" / "vr05" / f"{frame:06d}.png")
        return ["track", str(seq), "--out", str(tmp / "o"), "--init", "groundtruth", "--frames", "0:2"], expect
    CASES.append(Case(name, build))


mask_case("mask_cut_first_frame", 0, lambda p: cut(p, 0.5), "000000.png")      # read as the sequence opens
mask_case("mask_empty_file_second_frame", 1, lambda p: p.write_bytes(b""),
          "000001.png: cannot read this mask image; the 1 frame tracked so far is in")
mask_case("mask_text_second_frame", 1, lambda p: p.write_text("not a picture"), "000001.png")
mask_case("mask_other_size", 1, lambda p: cv2.imwrite(str(p), np.zeros((100, 120), np.uint8)), "000001.png")
mask_case("mask_sixteen_bit", 1, lambda p: cv2.imwrite(str(p), cv2.imread(str(p), 0).astype(np.uint16) * 257),
          lambda tmp: read_track(tmp / "o").num_frames == 2 or pytest.fail("2 frames expected"))


def gt_case(name: str, fn: Callable, needle):
    def build(base, tmp, env):
        seq = copy(base, tmp)
        edit_json(seq / "groundtruth.json", fn)
        return track_argv(seq, tmp / "o"), needle
    CASES.append(Case(name, build))


# issue 26 cause #12: fps <= 0 from a groundtruth.json (a ZeroDivisionError, negative BVH frame times)
gt_case("gt_fps_zero", lambda d: d.update(fps=0), "groundtruth.json: fps")
gt_case("gt_fps_negative", lambda d: d.update(fps=-30), "groundtruth.json: fps")
gt_case("gt_fps_text", lambda d: d.update(fps="fast"), "groundtruth.json")
gt_case("gt_frames_missing", lambda d: d.update(joints3d=d["joints3d"][:1]), "groundtruth.json")
gt_case("gt_joint_two_coordinates", lambda d: d["joints3d"][0].__setitem__(0, [1.0, 2.0]), "groundtruth.json")
gt_case("gt_joint_names_missing", lambda d: d.pop("joint_names"), "groundtruth.json")
gt_case("gt_unknown_joints_null", lambda d: [f.__setitem__(5, None) for f in d["joints3d"]],
        lambda tmp: read_track(tmp / "o").num_frames == 1 or pytest.fail("1 frame expected"))


@case("gt_cut")
def _(base, tmp, env):
    seq = copy(base, tmp)
    cut(seq / "groundtruth.json", 0.3)
    return track_argv(seq, tmp / "o"), "groundtruth.json"


# track.json read by evaluate, export, view
def track_case(name: str, command: list[str], damage: Callable[[Path], None], needle):
    def build(base, tmp, env):
        out = copy(base, tmp, "track")
        damage(out / "track.json")
        argv = [a.replace("{seq}", str(base / "seq")).replace("{dir}", str(out)).replace("{tmp}", str(tmp))
                for a in command]
        return argv, needle
    CASES.append(Case(name, build))


EVALUATE = ["evaluate", "{seq}", "{dir}"]
EXPORT_TRC = ["export", "{dir}", "--format", "trc"]
track_case("track_json_cut_evaluate", EVALUATE, lambda p: cut(p, 0.5), "track.json")
track_case("track_json_cut_export", EXPORT_TRC, lambda p: cut(p, 100), "track.json")
track_case("track_json_poses_shape", EVALUATE, lambda p: edit_json(p, lambda d: d.update(poses=[[0.0] * 5])),
           "track.json")
track_case("track_json_es_text", EVALUATE, lambda p: edit_json(p, lambda d: d.update(es="high")), "track.json")
track_case("track_json_format", ["export", "{dir}", "--format", "bvh"],
           lambda p: edit_json(p, lambda d: d.update(format="other/2")), "not a torchtrack-track/1")
track_case("track_json_fps_negative", ["export", "{dir}", "--format", "bvh"],
           lambda p: edit_json(p, lambda d: d.update(fps=-1)), "frame rate")
track_case("track_json_fps_zero_c3d", ["export", "{dir}", "--format", "c3d"],
           lambda p: edit_json(p, lambda d: d.update(fps=0)), "frame rate")
track_case("track_json_no_frames", ["export", "{dir}", "--format", "json"],
           lambda p: edit_json(p, lambda d: d.update(poses=[], joints3d=[], es=[])), "no frames")
track_case("track_json_other_sequence", EVALUATE, lambda p: edit_json(p, lambda d: d.update(sequence="other")),
           "not of")
track_case("track_json_unknown_view", ["view", "{seq}", "{dir}", "--no-video"],
           lambda p: edit_json(p, lambda d: d.update(views=["vr03", "vr99", "vr13"])), "vr99")
track_case("track_json_body_negative", EVALUATE,
           lambda p: edit_json(p, lambda d: d["body"].update(thigh_length=-0.4)), "thigh_length -0.4")
track_case("track_json_body_null", ["export", "{dir}", "--format", "bvh"],
           lambda p: edit_json(p, lambda d: d["body"].update(calf_length=None)), "track.json")
track_case("track_json_first_frame_negative", EVALUATE,      # an IndexError in evaluate, an odd TRC from export
           lambda p: edit_json(p, lambda d: d.update(first_frame=-5)), "first_frame (-5)")
track_case("track_json_config_text", EVALUATE, lambda p: edit_json(p, lambda d: d.update(config="x")), "config")
track_case("track_json_missing", EVALUATE, lambda p: p.unlink(), "track.json")
track_case("track_json_unknown_joint_trc", EXPORT_TRC,        # null, as strict JSON writes NaN: an empty cell
           lambda p: edit_json(p, lambda d: d["joints3d"][0].__setitem__(3, [None, None, None])),
           lambda tmp: "\t\t\t" in (tmp / "track" / "track.trc").read_text() or pytest.fail("no empty cells"))
track_case("track_json_poses_null", EVALUATE,
           lambda p: edit_json(p, lambda d: d["poses"][1].__setitem__(4, None)), "poses")
track_case("track_json_export_keypoints", ["export", "{dir}", "--format", "json", "--out", "{tmp}/kp"],
           lambda p: None, lambda tmp: len(list((tmp / "kp").glob("*.json"))) == 2 or pytest.fail("2 files"))


# output paths: a file, a folder, a link, a device, empty, unwritable, full, locked (issue 26 cause #3; #1 and #10
# for export; #6: a second run into one --out)
@case("track_out_is_a_file")
def _(base, tmp, env):
    (tmp / "o").write_text("a file")
    return track_argv(base / "seq", tmp / "o"), "is a file"


@case("track_out_inside_a_file")
def _(base, tmp, env):
    (tmp / "f").write_text("a file")
    return track_argv(base / "seq", tmp / "f" / "o"), "cannot create"


@case("track_out_empty")
def _(base, tmp, env):
    return track_argv(base / "seq", ""), "--out ''"


@case("track_json_is_a_folder")
def _(base, tmp, env):
    (tmp / "o" / "track.json").mkdir(parents=True)
    return track_argv(base / "seq", tmp / "o"), "track.json: is a folder"


@case("track_bvh_is_a_link")
def _(base, tmp, env):
    (tmp / "o").mkdir()
    (tmp / "kept").write_text("keep me")
    (tmp / "o" / "track.bvh").symlink_to(tmp / "kept")
    return track_argv(base / "seq", tmp / "o"), "track.bvh: is a symbolic link"


def _failing_replace(code: int):
    def replace(src, dst):
        raise OSError(code, os.strerror(code), str(dst))
    return replace


@case("track_disk_full")
def _(base, tmp, env):
    env.mp.setattr(os, "replace", _failing_replace(errno.ENOSPC))
    return track_argv(base / "seq", tmp / "o"), "No space left on device"


@case("evaluate_disk_full_keeps_metrics")
def _(base, tmp, env):
    out = copy(base, tmp, "track")
    (out / "metrics.json").write_text("{}")
    env.mp.setattr(os, "replace", _failing_replace(errno.ENOSPC))
    return ["evaluate", str(base / "seq"), str(out)], "previous version is kept"


@case("synth_read_only")
def _(base, tmp, env):
    env.mp.setattr(os, "replace", _failing_replace(errno.EROFS))
    return ["synth", "--out", str(tmp / "s"), "--frames", "1", "--views", "vr03"], "Read-only file system"


@case("convert_no_permission")
def _(base, tmp, env):
    def mkstemp(*a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), k.get("dir"))
    env.mp.setattr("tempfile.mkstemp", mkstemp)
    return ["calib", "convert", str(base / "seq"), "--out", str(tmp / "o")], "Permission denied"


@case("convert_emitter_not_available")
def _(base, tmp, env):
    from torchtrack.io import outputs

    real = cv2.FileStorage

    def storage(path, mode):
        if mode == cv2.FILE_STORAGE_WRITE:
            raise cv2.error("OpenCV(5.1.0) persistence.cpp: error: (-2:Unspecified error) Emitter is not available")
        return real(path, mode)
    env.mp.setattr(outputs.cv2, "FileStorage", storage)
    return ["calib", "convert", str(base / "seq"), "--out", str(tmp / "o")], "intri.yml: OpenCV cannot write it"


@case("export_out_device")
def _(base, tmp, env):
    return ["export", str(base / "track"), "--format", "bvh", "--out", "/dev/null"], "not a regular file"


@case("export_out_folder_for_trc")
def _(base, tmp, env):
    (tmp / "d").mkdir()
    return ["export", str(base / "track"), "--format", "trc", "--out", str(tmp / "d")], "is a folder"


@case("export_json_out_is_a_file")
def _(base, tmp, env):
    (tmp / "kp").write_text("x")
    return ["export", str(base / "track"), "--format", "json", "--out", str(tmp / "kp")], "is a file"


@case("export_out_new_folders")
def _(base, tmp, env):
    return (["export", str(base / "track"), "--format", "c3d", "--out", str(tmp / "a" / "b" / "t.c3d")],
            lambda tmp: (tmp / "a" / "b" / "t.c3d").stat().st_size > 0 or pytest.fail("empty c3d"))


@case("export_out_empty")
def _(base, tmp, env):
    return ["export", str(base / "track"), "--format", "trc", "--out", ""], "--out ''"


@case("synth_out_is_a_file")
def _(base, tmp, env):
    (tmp / "s").write_text("x")
    return ["synth", "--out", str(tmp / "s"), "--frames", "1"], "is a file"


@case("calib_convert_out_is_a_file")
def _(base, tmp, env):
    (tmp / "o").write_text("x")
    return ["calib", "convert", str(base / "calib.toml"), "--out", str(tmp / "o")], "is a file"


def _locked(argv_of: Callable[[Path, Path], list[str]]):
    """A run into a folder another run holds (the lock taken here as that run would)."""
    def build(base, tmp, env):
        env.stack.enter_context(claim_folder(tmp / "o"))
        return argv_of(base, tmp), "another torchtrack run"
    return build


CASES += [Case("track_locked", _locked(lambda b, t: track_argv(b / "seq", t / "o"))),
          Case("synth_locked", _locked(lambda b, t: ["synth", "--out", str(t / "o"), "--frames", "1"])),
          Case("convert_locked", _locked(lambda b, t: ["calib", "convert", str(b / "calib.toml"), "--out",
                                                        str(t / "o")])),
          Case("experiment_locked", _locked(lambda b, t: ["experiment", "track", "--data", str(b / "seq"),
                                                           "--out", str(t / "o"), "--workers", "1"]))]


# options bounded by what exists (issue 26 causes #13 and #14)
@case("hypotheses_beyond_memory")
def _(base, tmp, env):
    return track_argv(base / "seq", tmp / "o", "--hypotheses", "100000000"), "at most --hypotheses"


@case("end_hypotheses_beyond_memory")
def _(base, tmp, env):
    return track_argv(base / "seq", tmp / "o", "--end-hypotheses", "100000000"), "at most --end-hypotheses"


@case("calib_check_frames_beyond")
def _(base, tmp, env):
    return ["calib", "check", str(base / "seq"), "--frames", "100000"], "has 3 frames"


@case("calib_check_frames_zero")
def _(base, tmp, env):
    return ["calib", "check", str(base / "seq"), "--frames", "0"], "--frames 0"


@case("calib_check_two_views")
def _(base, tmp, env):
    return ["calib", "check", str(base / "seq"), "--views", "vr03,vr05"], "at least 3 views"


@case("track_frames_beyond")
def _(base, tmp, env):
    return ["track", str(base / "seq"), "--out", str(tmp / "o"), "--frames", "5:9"], "--frames"


@case("threads_beyond_the_cpus")
def _(base, tmp, env):                          # 100000 threads crashed PyTorch (a segmentation fault)
    return track_argv(base / "seq", tmp / "o", "--threads", "100000"), "at most --threads"


@case("iterations_beyond")
def _(base, tmp, env):                          # ran for hours on the first frame
    return track_argv(base / "seq", tmp / "o", "--iterations", "100000000"), "at most 100"


@case("spacing_tiny")
def _(base, tmp, env):                          # asked PyTorch for 500 GB: an internal error
    return track_argv(base / "seq", tmp / "o", "--spacing", "1e-9"), "--spacing"


@case("end_spacing_inf")
def _(base, tmp, env):                          # no samples at all: a track of nothing, exit 0
    return track_argv(base / "seq", tmp / "o", "--end-spacing", "inf"), "--end-spacing"


@case("bad_choice_is_one_line")
def _(base, tmp, env):
    return ["calib", "convert", str(base / "calib.toml"), "--out", str(tmp / "o"), "--unit", "km"], "--unit"


@case("synth_noise_nan")
def _(base, tmp, env):
    return ["synth", "--out", str(tmp / "s"), "--frames", "1", "--noise", "nan"], "--noise"


@case("synth_view_twice")
def _(base, tmp, env):
    return ["synth", "--out", str(tmp / "s"), "--frames", "1", "--views", "vr03,vr03"], "named more than once"


# the other commands' inputs
@case("masks_missing_recording")
def _(base, tmp, env):
    return ["masks", str(tmp / "nothing"), "--out", str(tmp / "o")], "recording folder not found"


@case("masks_recording_without_videos")
def _(base, tmp, env):
    (tmp / "rec").mkdir()
    shutil.copy(base / "calib.toml", tmp / "rec" / "calib.toml")
    return ["masks", str(tmp / "rec"), "--out", str(tmp / "o")], str(tmp / "rec")


@case("masks_recording_bad_calibration")
def _(base, tmp, env):
    (tmp / "rec" / "videos").mkdir(parents=True)
    (tmp / "rec" / "calib.toml").write_text("[cam\n")
    return ["masks", str(tmp / "rec"), "--out", str(tmp / "o")], "rec"


@case("bench_missing_sequence")
def _(base, tmp, env):
    return ["bench", "--seq", str(tmp / "nope"), "--frames", "1"], "nope"


@case("bench_frames_zero")
def _(base, tmp, env):
    return ["bench", "--frames", "0"], "--frames"


@case("demo_one_frame")
def _(base, tmp, env):
    return ["demo", "--out", str(tmp / "d"), "--frames", "1"], "--frames"


@case("demo_out_is_a_file")
def _(base, tmp, env):
    (tmp / "d").write_text("x")
    return ["demo", "--out", str(tmp / "d"), "--frames", "2"], "is a file"


@case("view_rerun_is_a_folder")
def _(base, tmp, env):
    pytest.importorskip("rerun")
    out = copy(base, tmp, "track")
    (tmp / "r.rrd").mkdir()
    return ["view", str(base / "seq"), str(out), "--no-video", "--rerun", str(tmp / "r.rrd")], "is a folder"


@case("view_frame_beyond")
def _(base, tmp, env):
    out = copy(base, tmp, "track")
    return ["view", str(base / "seq"), str(out), "--no-video", "--frame", "99"], "--frame"


@case("experiment_missing_data")
def _(base, tmp, env):
    return ["experiment", "track", "--data", str(tmp / "nope"), "--out", str(tmp / "o")], "nope"


@case("experiment_only_sequence_unreadable")
def _(base, tmp, env):
    seq = copy(base, tmp / "data")
    cut_inside(seq / "intri.yml", "K_vr05: !!opencv-matrix", 11)
    return ["experiment", "track", "--data", str(tmp / "data"), "--out", str(tmp / "o"), "--workers", "1"], \
        "intri.yml"


@case("experiment_one_sequence_unreadable_the_other_runs")
def _(base, tmp, env):
    """issue 26 cause #4 in experiment track: a bad sequence killed the whole run; now its row stays empty."""
    copy(base, tmp / "data", "seq")
    bad = Path(shutil.copytree(base / "seq", tmp / "data" / "bad"))
    cut_inside(bad / "intri.yml", "K_vr05: !!opencv-matrix", 11)

    def sane(tmp):
        rows = (tmp / "o" / "summary.csv").read_text().splitlines()
        assert len(rows) == 3 and rows[1].startswith("bad,,") and rows[2].startswith("seq,3,")
    return ["experiment", "track", "--data", str(tmp / "data"), "--out", str(tmp / "o"), "--workers", "1"], sane


@case("evaluate_reference_missing")
def _(base, tmp, env):
    out = copy(base, tmp, "track")
    return ["evaluate", str(base / "seq"), str(out), "--reference", str(tmp / "r.trc")], "r.trc"


@case("evaluate_reference_cut")
def _(base, tmp, env):
    out = copy(base, tmp, "track")
    assert main(["export", str(out), "--format", "trc", "--out", str(tmp / "r.trc"), "--quiet"]) == 0
    cut(tmp / "r.trc", 0.02)
    return ["evaluate", str(base / "seq"), str(out), "--reference", str(tmp / "r.trc")], "r.trc"


# ---- the test ----------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_every_bad_input_is_one_line_or_a_sane_success(case, base, tmp_path, capsys, monkeypatch):
    """issue 26: exit 2 with one stderr line naming the culprit, or exit 0 with sane outputs;
    never exit 1 or a traceback (causes #3, #4, #5, #6, #8, #12, #13, #14 among them)."""
    with contextlib.ExitStack() as stack:
        argv, expect = case.build(base, tmp_path, SimpleNamespace(mp=monkeypatch, stack=stack))
        capsys.readouterr()
        try:
            rc = main([str(a) for a in argv] + ["--quiet"])
        except SystemExit as e:                     # argparse's refusals: exit 2 after one line
            rc = e.code
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and "internal error" not in err, err
    if callable(expect):
        assert rc == 0, err
        expect(tmp_path)
    else:
        assert rc == 2, err
        assert len(err.splitlines()) == 1, err
        assert expect in err, err
    assert not list(tmp_path.rglob("*.tmp*")), "a temporary file was left behind"


def test_the_table_is_wide_enough():
    """The issue asks for at least 60 cases across every command."""
    assert len(CASES) >= 60
    assert len({c.name for c in CASES}) == len(CASES)
