"""Synthetic sequences: both layouts open as a Sequence with consistent ground truth."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import (DOF_NAMES, GIRDLE_DOFS, JOINT_INDEX, JOINT_NAMES, LUMBAR_DOFS, PART_NAMES, BodyModel,
                                   default_shape)
from torchtrack.checks import InputError
from torchtrack.fit.render import render_silhouettes
from torchtrack.io.sequence import Sequence
from torchtrack.synth.synthesize import VIEWS, mobo_rig, synthesize

SHARED = Path(__file__).resolve().parents[2].parent / "shared"


def _masks(seq: Sequence) -> np.ndarray:
    return np.stack([seq.masks(f).numpy() for f in range(seq.num_frames)])     # (F, V, H, W)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    return synthesize(out, views=["vr03", "vr13"], frames=5, noise=0, seed=3)


def test_native_sequence_opens_with_groundtruth(clean):
    assert (clean / "masks" / "vr03" / "000000.png").is_file()
    seq = Sequence.open(clean)
    assert seq.layout == "native" and seq.views == ["vr03", "vr13"] and seq.num_frames == 5
    assert seq.fps == 30 and seq.groundtruth.shape == (5, 17, 3)
    assert seq.cameras.sizes.tolist() == [[486, 640], [486, 640]]
    gt = json.loads((clean / "groundtruth.json").read_text())
    assert gt["joint_names"] == JOINT_NAMES and gt["dof_names"] == DOF_NAMES
    # the ground truth is the rendered body's joints
    body = BodyModel(gt["body"], dtype=torch.float64)
    poses = torch.tensor(gt["poses"], dtype=torch.float64)
    joints = forward_kinematics(body, poses).joints
    np.testing.assert_allclose(seq.groundtruth.double().numpy(), joints.numpy(), atol=1e-4)
    # the body is not the tracker's default
    default = default_shape()
    assert any(abs(gt["body"][k] / default[k] - 1) > 0.01 for k in ("thigh_length", "torso_a", "calf_b"))
    # the subject stands on a treadmill at the origin, facing +x (left hip at +y)
    J = seq.groundtruth.numpy()
    assert np.abs(J[:, JOINT_INDEX["pelvis"], :2]).max() < 0.1
    assert (J[:, JOINT_INDEX["l_hip"], 1] > J[:, JOINT_INDEX["r_hip"], 1]).all()
    assert J[..., 2].min() > -0.01 and J[:, JOINT_INDEX["head"], 2].min() > 1.4

    # the clean masks are exactly the rendered body, the foreground area is a person's
    masks = _masks(seq)
    rendered = render_silhouettes(body, poses, seq.cameras.to(torch.float64), list(range(len(PART_NAMES))))
    assert np.array_equal(rendered.numpy(), masks)
    area = masks.mean(axis=(2, 3))
    assert ((area > 0.02) & (area < 0.10)).all()
    ys, xs = np.nonzero(masks[0, 0])
    assert 280 < ys.max() - ys.min() < 420                  # a ~1.75 m person ~5 m away, f ~1000 px
    uv = seq.cameras.project(seq.groundtruth[:, None, JOINT_INDEX["pelvis"]][:, :, None].expand(-1, 2, -1, -1))
    u, v = uv[..., 0, 0].round().long(), uv[..., 0, 1].round().long()
    for f in range(5):
        for k in range(2):
            assert masks[f, k, v[f, k], u[f, k]] == 1        # the pelvis projects into the silhouette


def test_noise_changes_masks_moderately_and_deterministically(clean, tmp_path):
    noisy = synthesize(tmp_path / "noisy", views=["vr03", "vr13"], frames=5, noise=1, seed=3)
    a, b = _masks(Sequence.open(clean)), _masks(Sequence.open(noisy))
    xor = (a != b).sum(axis=(2, 3)) / a.sum(axis=(2, 3))
    assert (xor > 0.01).all() and (xor < 0.4).all()
    again = synthesize(tmp_path / "again", views=["vr13"], frames=2, noise=1, seed=3)
    assert np.array_equal(_masks(Sequence.open(again))[:, 0], b[:2, 1])   # same seed, same view -> same


def test_mobo_layout(tmp_path):
    seq_dir = synthesize(tmp_path / "root", views=["vr03", "vr07"], frames=3, noise=0.5, layout="mobo",
                         gait="fast", seed=1)
    assert seq_dir == tmp_path / "root" / "moboBgSub" / "synth01" / "fastWalk"
    assert (seq_dir / "vr07_7" / "sil10002.pbm").is_file() and (tmp_path / "root" / "intri.yml").is_file()
    seq = Sequence.open(seq_dir)
    assert seq.layout == "mobo" and seq.views == ["vr03", "vr07"] and seq.num_frames == 3
    assert seq.groundtruth.shape == (3, 17, 3)
    assert 0.01 < seq.masks(0).float().mean() < 0.1          # no polarity flip needed
    assert not any(seq._flip.values())


def test_rig_is_mobo_like():
    cams = mobo_rig()
    assert cams.names == list(VIEWS) == ["vr03", "vr05", "vr07", "vr13", "vr16", "vr17"]
    c = cams.centers
    dist = c[:, :2].norm(dim=-1)
    assert ((dist > 4.0) & (dist < 5.5)).all()
    assert (c[4:, 2] > 2.0).all() and (c[:4, 2] < 1.6).all()                 # vr16, vr17 high
    assert abs(float(c[0, 0])) < 0.3 and float(c[0, 1]) < -4                  # vr03 on the side
    assert float(c[2, 0]) > 4                                                 # vr07 in front
    assert float(c[3, 0]) < -3                                                # vr13 behind
    assert ((cams.dist[:, 0] <= -0.09) & (cams.dist[:, 0] >= -0.19)).all()
    assert (cams.K[:, 0, 0] - 1000).abs().max() < 50
    assert not mobo_rig(distortion=False).dist.any()
    with pytest.raises(InputError, match="vr99"):
        mobo_rig(["vr99"])


def test_bvh_motion(tmp_path):
    path = SHARED / "motions" / "walk1.bvh"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    seq = Sequence.open(synthesize(tmp_path / "bvh", motion=path, views=["vr05"], frames=3, noise=0, start=200))
    J = seq.groundtruth.numpy()
    assert np.abs(J[:, JOINT_INDEX["pelvis"], :2]).max() < 0.15                # on the treadmill
    feet = J[:, [JOINT_INDEX["l_toe"], JOINT_INDEX["r_toe"], JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]], 2]
    assert feet.min() < 0.08
    assert seq.masks(0).float().mean() > 0.01
    with pytest.raises(InputError, match="walk1.bvh"):
        synthesize(tmp_path / "late", motion=path, frames=3, start=100000)


def test_bvh_motion_with_a_bending_trunk(tmp_path):
    """``body_model="bending"``: the trunk bends as the BVH's spine (the lumbar angles fitted to
    its neck and shoulders); ``"articulated"``: the shoulders move too (the clavicles); the
    paper's body keeps both 0."""
    path = SHARED / "motions" / "cmu_131_01.bvh"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    lumbar = [DOF_NAMES.index(n) for n in LUMBAR_DOFS]
    girdle = [DOF_NAMES.index(n) for n in GIRDLE_DOFS]
    poses = {}
    for model in ("paper", "bending", "articulated"):
        out = synthesize(tmp_path / model, motion=path, views=["vr05"], frames=3, noise=0, start=90, body_model=model)
        poses[model] = np.array(json.loads((out / "groundtruth.json").read_text())["poses"])
    assert np.abs(poses["paper"][:, lumbar + girdle]).max() == 0 and np.abs(poses["bending"][:, lumbar]).max() > 0.02
    assert np.abs(poses["bending"][:, girdle]).max() == 0
    assert np.abs(poses["articulated"][:, girdle]).max() > 0.02       # the BVH's clavicles move its shoulders
