"""The one check every calibration passes through (``torchtrack.io.camera_checks``): real rigs
pass; each impossible camera is refused in one line naming the file, the camera and the value."""
import math

import numpy as np
import pytest
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.calibration import read_calibration
from torchtrack.io.camera_checks import check_cameras
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.opencv_xml import write_camera_files
from torchtrack.io.pose2sim import write_toml
from torchtrack.synth.synthesize import mobo_rig


def changed(cams: Cameras, view: str, **values) -> Cameras:
    """The rig with one camera's K / dist / R / T / sizes changed by functions of their values."""
    i = cams.names.index(view)
    parts = {k: getattr(cams, k).clone() for k in ("K", "dist", "R", "T", "sizes")}
    for k, fn in values.items():
        parts[k][i] = fn(parts[k][i])
    return Cameras(list(cams.names), parts["K"], parts["dist"], parts["R"], parts["T"], parts["sizes"])


def check(cams: Cameras):
    files = [f"calib/{n}.xml" for n in cams.names]
    check_cameras(cams, files, files)


def set_(index, value):
    def fn(t):
        t[index] = value
        return t
    return fn


def test_real_and_synthetic_rigs_pass(make_cameras, shared):
    check(mobo_rig(["vr03", "vr05", "vr07", "vr13", "vr16", "vr17"]))
    check(make_cameras(dist=(-0.3, 0.1, 0.001, -0.001, 0.0)))                    # a wide-angle lens
    check(mobo_rig(["vr03"]))                                                    # one camera: no volume
    for path in ("sequences/dev_walk1", "sequences/dev_cmu131", "recordings/p2s_balance"):
        if (shared / path).is_dir():
            read_calibration(shared / path)                                      # raises if refused


TURN = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))    # 180 deg about the camera's own y axis


@pytest.mark.parametrize("change, says", [                                   # issue 26 causes #5 and #8
    (dict(K=set_((0, 0), math.nan)), "calib/vr05.xml: camera vr05's K is not finite"),
    (dict(K=set_((1, 1), math.inf)), "camera vr05's K is not finite"),
    (dict(K=set_((0, 0), 0.0)), r"focal lengths \(fx 0, fy"),
    (dict(K=set_((1, 1), -990.0)), r"focal lengths .*fy -990 px\) must be positive"),
    (dict(K=set_((2, 0), 1.0)), "last row"),
    (dict(dist=set_(0, math.nan)), "distortion is not finite"),
    (dict(dist=set_(0, 40.0)), r"radial distortion \(k1 40"),
    (dict(dist=set_(0, -3.0)), "radial distortion"),                         # folds the image back
    (dict(dist=set_(4, 300.0)), "radial distortion"),
    (dict(dist=set_(3, 0.3)), "tangential"),
    (dict(R=lambda R: torch.zeros(3, 3, dtype=R.dtype)), "not orthonormal"),
    (dict(R=lambda R: 1.01 * R), r"not orthonormal \(max \|R R\^T - I\| = 0.0201"),
    (dict(R=lambda R: -R), r"reflection \(determinant -1"),
    (dict(R=set_((0, 0), math.nan)), "R is not finite"),
    (dict(T=set_(1, math.inf)), "T is not finite"),
    (dict(R=lambda R: TURN @ R, T=lambda T: TURN @ T), "camera vr05 faces away from the capture volume"),
])
def test_impossible_cameras_are_one_line_naming_file_camera_value(change, says):
    rig = mobo_rig(["vr03", "vr05", "vr07", "vr13"])
    with pytest.raises(InputError, match=says) as err:
        check(changed(rig, "vr05", **change))
    assert "\n" not in str(err.value) and "vr05" in str(err.value)


def test_a_rotation_written_to_six_digits_passes():
    rig = mobo_rig(["vr03", "vr05", "vr07"])
    check(changed(rig, "vr05", R=lambda R: torch.tensor(np.round(R.numpy(), 6))))


@pytest.mark.parametrize("fmt", ["yml", "toml", "xml"])
def test_every_reader_and_calib_convert_check(tmp_path, fmt, capsys):
    """Each format's reader names its own file: intri.yml for K, extri.yml for R and T, the TOML,
    the camera's XML; calib convert refuses what it would have written (issue 26 cause #5)."""
    from torchtrack.commands.cli import main
    bad = changed(mobo_rig(["vr03", "vr05", "vr07"]), "vr07", K=set_((0, 0), -1.0), R=lambda R: -R)
    if fmt == "yml":
        write_easymocap(bad, tmp_path / "intri.yml", tmp_path / "extri.yml")
        file = "intri.yml"
    elif fmt == "toml":
        write_toml(bad, tmp_path / "calib.toml")
        file = "calib.toml"
    else:
        write_camera_files(bad, tmp_path / "calib")
        file = "vr07.xml"
    with pytest.raises(InputError, match=f"{file}: camera vr07's focal lengths"):
        read_calibration(tmp_path)
    assert main(["calib", "convert", str(tmp_path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and file in err
    assert not (tmp_path / "out" / "intri.yml").exists()


def test_a_reflection_is_named_in_extri_yml(tmp_path):
    write_easymocap(changed(mobo_rig(["vr03", "vr05", "vr07"]), "vr05", R=lambda R: -R), tmp_path / "intri.yml",
                    tmp_path / "extri.yml")
    with pytest.raises(InputError, match="extri.yml: camera vr05's rotation"):
        read_calibration(tmp_path)


def test_half_read_opencv_files_are_named(tmp_path):                       # issue 26 cause #4
    """A YAML cut inside an !!opencv-matrix tag, or 'nan' in an XML <data>: OpenCV's assertion
    (cv2.error, two lines) becomes one line naming the file."""
    write_easymocap(mobo_rig(["vr03", "vr05"]), tmp_path / "intri.yml", tmp_path / "extri.yml")
    data = (tmp_path / "intri.yml").read_bytes()
    for at in range(data.index(b"K_vr05"), data.index(b"K_vr05") + 60, 3):
        (tmp_path / "intri.yml").write_bytes(data[:at])
        with pytest.raises(InputError, match="intri.yml") as err:
            read_calibration(tmp_path)
        assert "\n" not in str(err.value)
    write_camera_files(mobo_rig(["vr03", "vr05"]), tmp_path / "x" / "calib")
    xml = tmp_path / "x" / "calib" / "vr05.xml"
    text = xml.read_text()
    start = text.index("<data>") + len("<data>")
    xml.write_text(text[:start] + "nan " + text[start:].split(None, 1)[1])
    with pytest.raises(InputError, match=r"vr05\.xml: CameraMatrix is not a matrix of plain numbers"):
        read_calibration(tmp_path / "x")
