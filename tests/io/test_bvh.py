"""BVH reading, joint mapping, unit detection and the write_bvh round trip."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import JOINT_INDEX, NUM_DOFS, BodyModel
from torchtrack.checks import InputError
from torchtrack.io.bvh import _normalize, map_joints, motion_joints, parse_bvh, read_bvh, world_positions, write_bvh

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
MOTIONS = SHARED / "motions"


def _random_poses(model: BodyModel, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = model.lower.clone(), model.upper.clone()
    lo[:3], hi[:3] = torch.tensor([-1.0, -1.0, 0.5]), torch.tensor([1.0, 1.0, 1.2])
    lo[3:6], hi[3:6] = -3.0, 3.0
    return lo + (hi - lo) * torch.rand(n, NUM_DOFS, generator=g, dtype=model.dtype)


@pytest.mark.parametrize("name, fps", [("walk1.bvh", 30), ("cmu_131_01.bvh", 120)])
def test_mocap_files_load(name, fps):
    path = MOTIONS / name
    if not path.is_file():
        pytest.skip(f"{path} not available")
    motion = read_bvh(path)
    assert motion.unit == "m"
    assert motion.fps == pytest.approx(fps, rel=1e-3)
    j = motion_joints(motion)
    assert j.shape == (motion.num_frames, 17, 3)
    assert np.isfinite(j).all()
    J = JOINT_INDEX
    for s in "lr":
        thigh = np.linalg.norm(j[:, J[f"{s}_hip"]] - j[:, J[f"{s}_knee"]], axis=-1)
        assert 0.35 < thigh.mean() < 0.5
        assert thigh.std() < 1e-6                      # rigid skeleton
    # z up: head above the pelvis above the ankles; the pelvis is the midpoint of the hips
    assert (j[:, J["head"], 2] > j[:, J["pelvis"], 2]).all()
    assert (j[:, J["pelvis"], 2] > j[:, J["l_ankle"], 2]).mean() > 0.99
    np.testing.assert_allclose(j[:, J["pelvis"]], 0.5 * (j[:, J["l_hip"]] + j[:, J["r_hip"]]), atol=1e-9)
    assert 0.6 < np.nanmedian(j[:, J["pelvis"], 2]) < 1.1
    # resampling to 30 fps keeps the duration
    j30 = motion_joints(motion, fps=30)
    assert abs(j30.shape[0] - (motion.num_frames - 1) * 30 / motion.fps - 1) <= 1


def test_cmu_and_humanoid_names_map():
    assert _normalize("mixamorig:LeftUpLeg") == ("l", "upleg")
    assert _normalize("l_hip") == ("l", "hip")
    assert _normalize("RightForeArm") == ("r", "forearm")
    assert _normalize("Bip01 R Calf") == ("r", "calf")
    assert _normalize("LHipJoint") == (None, "lhipjoint")
    assert _normalize("lowerback") == (None, "lowerback")
    for name, expect in (("walk1.bvh", {"l_shoulder": "left_shoulder", "head": "neck#end", "l_toe": "left_ankle#end"}),
                         ("cmu_131_01.bvh", {"l_hip": "LeftHip", "neck": "lowerneck", "l_toe": "LeftToe#end"})):
        path = MOTIONS / name
        if not path.is_file():
            pytest.skip(f"{path} not available")
        motion = read_bvh(path)
        jm = map_joints(motion)
        for joint, node in expect.items():
            assert motion.names[jm[joint][-1]] == node


@pytest.mark.parametrize("up", ["y", "z"])
def test_write_bvh_round_trip(tmp_path, up):
    model = BodyModel(dtype=torch.float64)
    poses = _random_poses(model, 25)
    path = write_bvh(tmp_path / "track.bvh", model, poses, fps=30, up=up)
    text = path.read_text()
    assert text.startswith("HIERARCHY\nROOT pelvis")
    assert "MOTION\nFrames: 25\nFrame Time: 0.03333333" in text
    motion = read_bvh(path)
    assert motion.unit == "m" and motion.num_frames == 25
    got = motion_joints(motion, fps=30)
    want = forward_kinematics(model, poses).joints.numpy()
    assert np.abs(got - want).max() < 1e-3


def test_write_bvh_of_other_shape_and_float32(tmp_path):
    from torchtrack.body.model import default_shape
    model = BodyModel(default_shape(1.6))
    poses = _random_poses(model, 5, seed=3)
    motion = read_bvh(write_bvh(tmp_path / "a.bvh", model, poses))
    got = motion_joints(motion)
    assert np.abs(got - forward_kinematics(model, poses).joints.double().numpy()).max() < 1e-3


TINY = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Zrotation Xposition Yposition Zposition Yrotation Xrotation
  JOINT arm
  {
    OFFSET 0 1 0
    CHANNELS 2 %s
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.5
%s 1 2 3 0 0 %s
"""


def test_channel_order_on_a_tiny_file():
    # arm: R = Rx(90) Ry(90) (listed X then Y) takes the end offset (0,1,0) to (0,0,1);
    # listed Y then X, R = Ry(90) Rx(90) takes it to (1,0,0). The root translation is (1,2,3).
    xy = parse_bvh(TINY % ("Xrotation Yrotation", 0, "90 90"), unit="m")
    yx = parse_bvh(TINY % ("Yrotation Xrotation", 0, "90 90"), unit="m")
    pa = world_positions(xy)[0]
    pb = world_positions(yx)[0]
    np.testing.assert_allclose(pa[0], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pa[1], [1, 3, 3], atol=1e-12)
    np.testing.assert_allclose(pa[2], [1, 3, 4], atol=1e-12)
    np.testing.assert_allclose(pb[2], [2, 3, 3], atol=1e-12)
    # a root rotation listed before the positions still applies after the translation
    rz = parse_bvh(TINY % ("Xrotation Yrotation", 90, "0 0"), unit="m")
    np.testing.assert_allclose(world_positions(rz)[0, 2], [1 - 2, 2, 3], atol=1e-12)
    assert xy.names == ["hips", "arm", "arm#end"] and xy.end_site == [False, False, True]


def _scale_bvh(text: str, factor: float) -> str:
    """Scale the OFFSETs and the root position channels (the first three values) of a BVH."""
    head, motion = text.split("MOTION\n")
    head = re.sub(r"OFFSET (\S+) (\S+) (\S+)",
                  lambda m: "OFFSET " + " ".join(f"{float(v) * factor:.6f}" for v in m.groups()), head)
    lines = motion.splitlines()
    rows = []
    for line in lines[2:]:
        v = [float(x) for x in line.split()]
        v[:3] = [x * factor for x in v[:3]]
        rows.append(" ".join(f"{x:.6f}" for x in v))
    return head + "MOTION\n" + "\n".join(lines[:2] + rows) + "\n"


@pytest.mark.parametrize("unit, factor", [("cm", 100.0), ("mm", 1000.0), ("in", 1 / 0.0254)])
def test_unit_detection(tmp_path, unit, factor):
    model = BodyModel(dtype=torch.float64)
    poses = _random_poses(model, 4, seed=1)
    text = write_bvh(tmp_path / "m.bvh", model, poses).read_text()
    scaled = tmp_path / f"{unit}.bvh"
    scaled.write_text(_scale_bvh(text, factor))
    motion = read_bvh(scaled)
    assert motion.unit == unit
    want = forward_kinematics(model, poses).joints.numpy()
    assert np.abs(motion_joints(motion) - want).max() < 2e-3
    # an explicit unit wins over detection
    assert read_bvh(scaled, unit="m").unit == "m"


def test_mixamo_names_and_unit_override(tmp_path):
    model = BodyModel(dtype=torch.float64)
    poses = _random_poses(model, 3, seed=2)
    text = write_bvh(tmp_path / "m.bvh", model, poses).read_text()
    names = {"l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot", "l_shoulder": "LeftArm",
             "l_elbow": "LeftForeArm", "l_wrist": "LeftHand", "neck": "Neck", "pelvis": "Hips"}
    for ours, theirs in list(names.items()):
        if ours.startswith("l_"):
            names["r_" + ours[2:]] = theirs.replace("Left", "Right")
    for ours, theirs in names.items():
        text = re.sub(rf"(ROOT|JOINT) {ours}\n", rf"\1 mixamorig:{theirs}\n", text)
    path = tmp_path / "mixamo.bvh"
    path.write_text(text)
    motion = read_bvh(path)
    assert "mixamorig:LeftUpLeg" in motion.names
    want = forward_kinematics(model, poses).joints.numpy()
    assert np.abs(motion_joints(motion) - want).max() < 1e-3
    assert np.abs(motion_joints(motion, up="y") - want).max() < 1e-3


def test_bad_input_names_the_file(tmp_path):
    with pytest.raises(InputError, match="nope.bvh"):
        read_bvh(tmp_path / "nope.bvh")
    bad = tmp_path / "bad.bvh"
    bad.write_text("hello world")
    with pytest.raises(InputError, match="bad.bvh.*not a BVH"):
        read_bvh(bad)
    bad.write_text(TINY % ("Qrotation Yrotation", 0, "90 90"))
    with pytest.raises(InputError, match="bad.bvh.*unknown channel"):
        read_bvh(bad, unit="m")
    bad.write_text(TINY % ("Xrotation Yrotation", 0, "90 90"))
    with pytest.raises(InputError, match="bad.bvh.*cannot recognise"):
        motion_joints(read_bvh(bad, unit="m"))
    with pytest.raises(InputError, match="unknown unit"):
        read_bvh(bad, unit="furlong")
