"""Calibrations of other tools: Pose2Sim/anipose TOML, OpenCV XML per camera,
EasyMocap yml; unit and up-axis detection; sequences holding them; their errors."""
import shutil

import numpy as np
import pytest
import torch

from torchtrack.checks import InputError
from torchtrack.commands.cli import main
from torchtrack.geometry.camera import Cameras
from torchtrack.io.calibration import find_calibration, read_calibration
from torchtrack.io.easymocap import read_easymocap
from torchtrack.io.opencv_xml import write_camera_files
from torchtrack.io.pose2sim import read_toml, write_toml
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.io.world import detect_unit, detect_up, up_rotation
from torchtrack.synth.synthesize import mobo_rig, synthesize

RIG = ["vr03", "vr05", "vr07", "vr13", "vr16"]


def in_other_world(cams: Cameras, up: str) -> Cameras:
    """The same cameras in a world whose up axis is ``up`` (X_other = W^T X, so R_other = R W)."""
    W = torch.tensor(up_rotation(up), dtype=cams.R.dtype)
    return Cameras(list(cams.names), cams.K, cams.dist, cams.R @ W, cams.T, cams.sizes)


def assert_same_cameras(a: Cameras, b: Cameras, atol=1e-9):
    assert a.names == b.names and a.sizes.tolist() == b.sizes.tolist()
    for name in ("K", "dist", "R", "T"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=atol, rtol=0, msg=name)


@pytest.mark.parametrize("up", ["+y", "-z", "+z", "-x"])
@pytest.mark.parametrize("fmt", ["toml", "xml"])
def test_written_in_mm_any_up_reads_back_to_the_rig(tmp_path, up, fmt):
    rig = mobo_rig(RIG)
    other = in_other_world(rig, up)
    if fmt == "toml":
        src = write_toml(other, tmp_path / "calib.toml", scale=1000.0)
    else:
        write_camera_files(other, tmp_path / "calib", scale=1000.0)
        src = tmp_path / "calib"
    assert detect_up(other) == up
    back = read_calibration(src, dtype=torch.float64)
    assert back.kind == ("pose2sim" if fmt == "toml" else "opencv")
    assert_same_cameras(back.cameras, rig)


def test_unit_and_up_detection_and_overrides(tmp_path):
    rig = mobo_rig(RIG)
    assert detect_unit(rig) == "m" and detect_up(rig) == "+z"
    mm = Cameras(rig.names, rig.K, rig.dist, rig.R, rig.T * 1000, rig.sizes)
    assert detect_unit(mm) == "mm"
    cm = Cameras(rig.names, rig.K, rig.dist, rig.R, rig.T * 100, rig.sizes)
    write_toml(cm, tmp_path / "calib.toml")
    # 100 x 4.8 m looks like millimetres (a 0.48 m rig); --unit cm says what it is
    wrong = read_calibration(tmp_path, dtype=torch.float64).cameras
    assert float(wrong.centers.norm(dim=-1).max()) < 1.0
    assert_same_cameras(read_calibration(tmp_path, unit="cm", dtype=torch.float64).cameras, rig)
    # --up overrides detection: a z-up rig declared y-up is rotated (cameras then look sideways)
    turned = read_calibration(tmp_path, unit="cm", up="+y", dtype=torch.float64).cameras
    assert detect_up(turned) == "-y"
    # up vectors are exact: the rotation of each axis to +z
    for axis in ["+x", "-x", "+y", "-y", "-z"]:
        W = up_rotation(axis)
        np.testing.assert_allclose(W @ np.eye(3)[["xyz".index(axis[1])]][0] * (1 if axis[0] == "+" else -1),
                                   [0, 0, 1], atol=1e-15)
        np.testing.assert_allclose(W @ W.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(W) == pytest.approx(1.0)


POSE2SIM_TOML = """[cam_01]
name = "cam_01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1677.0, 0.0, 543.5], [ 0.0, 1676.0, 962.1], [ 0.0, 0.0, 1.0]]
distortions = [ -0.047, 0.22, -0.0001, 0.0002]
rotation = [ 1.67, 0.94, -0.68]
translation = [ 0.39, 0.84, 4.08]
fisheye = false

[cam_02]
name = "cam_02"
size = [ 1088.0, 1920.0]
matrix = [ [ 1679.0, 0.0, 540.0], [ 0.0, 1678.0, 960.0], [ 0.0, 0.0, 1.0]]
distortions = [ -0.04, 0.2, 0.0, 0.0]
rotation = [ 1.2, -1.1, 1.2]
translation = [ -0.5, 0.9, 4.5]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""


def test_reads_pose2sim_and_anipose_files(tmp_path):
    (tmp_path / "Calib_scene.toml").write_text(POSE2SIM_TOML)
    cams = read_toml(tmp_path / "Calib_scene.toml", dtype=torch.float64)
    assert cams.names == ["cam_01", "cam_02"]
    assert cams.sizes.tolist() == [[1920, 1088], [1920, 1088]]           # size is [w, h]
    assert cams.K[0, 1, 2] == 962.1 and cams.dist[0].tolist() == [-0.047, 0.22, -0.0001, 0.0002, 0.0]
    np.testing.assert_allclose(cams.R[1].numpy(), __import__("cv2").Rodrigues(np.array([1.2, -1.1, 1.2]))[0])
    assert find_calibration(tmp_path) == ("pose2sim", tmp_path / "Calib_scene.toml")   # the only *.toml
    # anipose: tables cam_0.. with the camera's name inside, other tables ignored
    text = POSE2SIM_TOML.replace('[cam_01]\nname = "cam_01"', '[cam_0]\nname = "A"').replace(
        '[cam_02]\nname = "cam_02"', '[cam_1]\nname = "B"') + "\n[capture_volume]\nvolume = 1.0\n"
    (tmp_path / "Calib_scene.toml").write_text(text)
    assert read_toml(tmp_path / "Calib_scene.toml").names == ["A", "B"]


@pytest.mark.parametrize("text, needle", [
    ("[cam_01\nname = 1", "not a valid TOML"),
    ("[metadata]\nerror = 0.0\n", "no camera tables"),
    (POSE2SIM_TOML.replace("fisheye = false", "fisheye = true", 1), "fisheye"),
    (POSE2SIM_TOML.replace("translation = [ 0.39, 0.84, 4.08]\n", ""), r"\[cam_01\].*translation"),
    (POSE2SIM_TOML.replace("[ 0.0, 0.0, 1.0]]", "]", 1), "matrix"),
])
def test_bad_toml_names_the_file(tmp_path, text, needle):
    (tmp_path / "calib.toml").write_text(text)
    with pytest.raises(InputError, match=f"calib.toml.*{needle}"):
        read_calibration(tmp_path)


def test_bad_xml_names_the_file(tmp_path):
    write_camera_files(mobo_rig(["vr03", "vr05"]), tmp_path / "calib")
    xml = tmp_path / "calib" / "vr05.xml"
    xml.write_text(xml.read_text().replace("CameraMatrix", "Camera"))
    with pytest.raises(InputError, match=r"vr05\.xml.*CameraMatrix"):
        read_calibration(tmp_path)
    xml.write_text("<?xml version='1.0'?><opencv_storage><Camera")
    with pytest.raises(InputError, match=r"vr05\.xml.*not a readable"):
        read_calibration(tmp_path)


def test_unparsable_intri_yml_is_exit_2_naming_the_file(tmp_path, capsys):
    """Found by an outside check: OpenCV raised SystemError (exit 1, 'internal error')."""
    seq = synthesize(tmp_path / "seq", frames=1, views=["vr03", "vr05"], noise=0)
    (seq / "intri.yml").write_text("%YAML:1.0\nK_a: [1, 2\n  names: {{{")
    assert main(["track", str(seq), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "intri.yml" in err and "internal error" not in err and len(err.strip().splitlines()) == 1


def test_calib_convert_cli(tmp_path, capsys):
    rig = mobo_rig(RIG)
    write_camera_files(in_other_world(rig, "-z"), tmp_path / "rec" / "calib", scale=1000.0, suffix=".yml")
    assert main(["calib", "convert", str(tmp_path / "rec" / "calib"), "--out", str(tmp_path / "seq")]) == 0
    assert_same_cameras(read_easymocap(tmp_path / "seq" / "intri.yml", tmp_path / "seq" / "extri.yml",
                                     dtype=torch.float64), rig)
    assert main(["calib", "convert", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2
    assert "no calibration found" in capsys.readouterr().err


@pytest.fixture(scope="module")
def yml_seq(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("calseq"), frames=4, views=["vr03", "vr05", "vr13"], noise=0.5,
                      seed=4)


def _copy_without_calibration(seq, dst):
    shutil.copytree(seq / "masks", dst / "masks")
    shutil.copy(seq / "groundtruth.json", dst / "groundtruth.json")
    return dst


def test_toml_and_xml_in_mm_y_up_track_like_the_yml(yml_seq, tmp_path):
    """Done-when: the same calibration as Pose2Sim TOML and as OpenCV XML (millimetres, y-up
    world) tracks to the same joints as the yml, within 1 mm."""
    rig = Sequence.open(yml_seq, dtype=torch.float64).cameras
    yup = in_other_world(rig, "+y")
    toml_seq = _copy_without_calibration(yml_seq, tmp_path / "toml")
    write_toml(yup, toml_seq / "calib.toml", scale=1000.0)
    xml_seq = _copy_without_calibration(yml_seq, tmp_path / "xml")
    write_camera_files(yup, xml_seq / "calib", scale=1000.0)
    joints = {}
    for name, seq in [("yml", yml_seq), ("toml", toml_seq), ("xml", xml_seq)]:
        out = tmp_path / f"track_{name}"
        assert main(["track", str(seq), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 0
        joints[name] = read_track(out).joints
    for name in ("toml", "xml"):
        err = (joints[name] - joints["yml"]).norm(dim=-1).max()
        assert float(err) < 1e-3, f"{name}: {float(err) * 1000:.3f} mm"
