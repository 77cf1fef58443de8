"""Exports: BVH, TRC as Pose2Sim writes it, C3D, EasyMocap keypoints3d JSON; each
reads back to the same joints, TRC and C3D also through independent readers from the package
index (trc-data-reader, ezc3d)."""
import json
import sys
from pathlib import Path

import ezc3d  # independent readers (the test extra installs them)
import numpy as np
import pytest
import torch
import trc  # the trc-data-reader package

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, GIRDLE_DOFS, JOINT_NAMES, LUMBAR_DOFS, BodyModel, default_shape
from torchtrack.checks import InputError
from torchtrack.commands.cli import main
from torchtrack.io.bvh import motion_joints, read_bvh
from torchtrack.io.c3d import read_c3d
from torchtrack.io.easymocap import read_keypoints3d
from torchtrack.io.track import Track, export_track, read_track, write_track
from torchtrack.io.trc import read_trc
from torchtrack.synth.gait import gait_poses

F, FIRST, FPS = 12, 5, 30.0


@pytest.fixture(scope="module")
def track() -> Track:
    model = BodyModel(default_shape(1.76), dtype=torch.float64)
    poses = gait_poses(F, FPS, "normal", model=model, dtype=torch.float64)
    poses[:, 0] += torch.linspace(0, 0.6, F, dtype=torch.float64)          # walking off the origin
    joints = forward_kinematics(model, poses).joints
    return Track("walk", ["vr03"], FPS, model.shape, poses, joints, torch.zeros(F, 1), first_frame=FIRST)


def test_trc_as_pose2sim_writes_it(track, tmp_path):
    path = export_track(track, "trc", tmp_path / "walk.trc")
    lines = path.read_text().splitlines()
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\twalk.trc"
    assert lines[1].split("\t") == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                                    "OrigDataStartFrame", "OrigNumFrames"]
    assert lines[2].split("\t") == ["30", "30", str(F), "17", "m", "30", str(FIRST), str(F)]
    assert [m for m in lines[3].split("\t")[2:] if m] == JOINT_NAMES
    assert lines[5].split("\t")[:2] == [str(FIRST), f"{FIRST / FPS:.6f}"]  # Frame#, Time = frame / rate
    names, rate, frames, joints = read_trc(path)
    assert names == JOINT_NAMES and rate == FPS and frames == list(range(FIRST, FIRST + F))
    torch.testing.assert_close(joints, track.joints, atol=1e-6, rtol=0)


def test_trc_read_by_trc_data_reader(track, tmp_path):
    path = export_track(track, "trc", tmp_path / "walk.trc")
    data = trc.TRCData()
    data.load(str(path))
    assert data["Markers"] == JOINT_NAMES and data["Units"] == "m" and data["DataRate"] == FPS
    assert data["NumFrames"] == F and data["Frame#"] == list(range(FIRST, FIRST + F))
    xyz = np.stack([np.asarray(data[n]) for n in JOINT_NAMES], 1)          # (F, 17, 3) TRC axes
    world = track.joints.numpy()
    np.testing.assert_allclose(xyz, world[..., [1, 2, 0]], atol=1e-6)     # Pose2Sim's zup2yup: X Y Z = y z x
    head, ankle = JOINT_NAMES.index("head"), JOINT_NAMES.index("l_ankle")
    assert (xyz[:, head, 1] > xyz[:, ankle, 1] + 1.2).all()                # Y is up


def test_c3d_round_trip_and_ezc3d(track, tmp_path):
    path = export_track(track, "c3d", tmp_path / "walk.c3d")
    labels, rate, joints = read_c3d(path)
    assert labels == JOINT_NAMES and rate == FPS
    torch.testing.assert_close(joints, track.joints, atol=1e-6, rtol=0)    # float32 storage
    c = ezc3d.c3d(str(path))
    assert [s.strip() for s in c["parameters"]["POINT"]["LABELS"]["value"]] == JOINT_NAMES
    assert c["parameters"]["POINT"]["UNITS"]["value"][0].strip() == "m"
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == FPS
    assert c["header"]["points"]["first_frame"] == FIRST                    # ezc3d counts from 0
    pts = c["data"]["points"]                                              # (4, 17, F)
    np.testing.assert_allclose(pts[:3].transpose(2, 1, 0), track.joints.numpy(), atol=1e-6)


def test_c3d_unknown_joints_are_invalid(track, tmp_path):
    joints = track.joints.clone()
    joints[3, 2] = float("nan")
    partial = Track("walk", ["vr03"], FPS, track.body, track.poses, joints, track.es)
    _, _, back = read_c3d(export_track(partial, "c3d", tmp_path / "p.c3d"))
    assert torch.isnan(back[3, 2]).all() and int(torch.isnan(back).any(-1).sum()) == 1


def test_keypoints3d_json(track, tmp_path):
    folder = export_track(track, "json", tmp_path / "keypoints3d")
    files = sorted(folder.glob("*.json"))
    assert [f.name for f in files] == [f"{FIRST + i:06d}.json" for i in range(F)]
    people = json.loads(files[0].read_text())
    assert isinstance(people, list) and people[0]["id"] == 0
    assert np.asarray(people[0]["keypoints3d"]).shape == (17, 4) and people[0]["keypoints3d"][0][3] == 1.0
    frames, joints = read_keypoints3d(folder)
    assert frames == list(range(FIRST, FIRST + F))
    torch.testing.assert_close(joints, track.joints, atol=1e-6, rtol=0)


def test_bvh_export_reads_back(track, tmp_path):
    path = export_track(track, "bvh", tmp_path / "walk.bvh")
    back = torch.tensor(motion_joints(read_bvh(path)))
    assert float((back - track.joints).norm(dim=-1).max()) < 1e-3


def test_a_bent_trunk_exports_to_bvh_and_reads_back(track, tmp_path):
    """The bending body's lumbar joint is a BVH joint of its own (between the pelvis and the
    neck and shoulders), and so is each clavicle (between the chest and the shoulder): a trunk
    bent forward, sideways and turned, shoulders raised and brought forward or back, reads
    back to its joints."""
    model = track.model()
    poses = track.poses.clone()
    for name, value in zip(LUMBAR_DOFS + GIRDLE_DOFS, (0.6, -0.3, 0.4, 0.4, 0.3, -0.1, -0.35)):
        poses[:, DOF_INDEX[name]] = value
    joints = forward_kinematics(model, poses).joints
    assert float((joints - track.joints).norm(dim=-1).max()) > 0.1                # really bent
    bent = Track("walk", ["vr03"], FPS, model.shape, poses, joints, torch.zeros(F, 1), first_frame=FIRST)
    path = export_track(bent, "bvh", tmp_path / "bent.bvh")
    assert "JOINT lumbar" in path.read_text() and "JOINT l_clavicle" in path.read_text()
    back = torch.tensor(motion_joints(read_bvh(path)))
    assert float((back - joints).norm(dim=-1).max()) < 1e-3


@pytest.mark.parametrize("older", [GIRDLE_DOFS, GIRDLE_DOFS + LUMBAR_DOFS], ids=["rigid shoulders", "rigid torso"])
def test_a_track_of_an_older_body_reads_with_its_missing_angles_0(track, tmp_path, older):
    """A track.json written before the shoulder girdle lists no clavicle DOFs, one written before
    the trunk could bend no lumbar DOFs either: it reads back with them 0, the other DOFs where
    they were."""
    write_track(tmp_path, track, bvh=False)
    data = json.loads((tmp_path / "track.json").read_text())
    keep = [i for i, n in enumerate(data["dof_names"]) if n not in older]
    data["dof_names"] = [data["dof_names"][i] for i in keep]
    data["poses"] = [[row[i] for i in keep] for row in data["poses"]]
    (tmp_path / "track.json").write_text(json.dumps(data))
    back = read_track(tmp_path)
    assert back.poses.shape == track.poses.shape
    torch.testing.assert_close(back.poses, track.poses, atol=1e-6, rtol=0)
    data["dof_names"] = data["dof_names"][1:]
    (tmp_path / "track.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="dof_names differ"):
        read_track(tmp_path)


def test_export_cli_defaults_and_errors(track, tmp_path, capsys, monkeypatch):
    write_track(tmp_path, track, bvh=False)
    for fmt, name in [("trc", "track.trc"), ("json", "keypoints3d"), ("bvh", "track.bvh")]:
        assert main(["export", str(tmp_path), "--format", fmt, "--quiet"]) == 0
        assert (tmp_path / name).exists()
    assert main(["export", str(tmp_path / "none"), "--format", "trc"]) == 2
    assert "not found" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "c3d", None)                         # the optional extra missing
    with pytest.raises(InputError, match=r"torchtrack\[c3d\]"):
        export_track(track, "c3d", tmp_path / "x.c3d")


def test_track_json_rounds_as_stated(track, tmp_path):
    """track.json holds poses to 6 decimals, joints to 5, E_S in % to 3 (numpy's rounding;
    Python's round() per number gave the same values) and reads back to them."""
    from torchtrack.io.track import read_track
    noisy = Track(track.sequence, track.views, track.fps, track.body, track.poses + 1.23456789e-4,
                  track.joints + 9.87654321e-5, torch.full((F, 1), 0.123456789), FIRST)
    d = noisy.to_json()
    assert d["poses"] == [[round(float(x), 6) for x in row] for row in noisy.poses.tolist()]
    assert d["joints3d"] == [[[round(float(c), 5) for c in j] for j in f] for f in noisy.joints.tolist()]
    assert d["es"][0] == [12.346]
    write_track(tmp_path, noisy, bvh=False)
    back = read_track(tmp_path)
    assert torch.allclose(back.poses, noisy.poses, atol=5e-7) and torch.allclose(back.joints, noisy.joints, atol=5e-6)


def test_autosave_spaces_writes_by_their_own_cost(monkeypatch):
    """Every ``every`` frames while writing is quick; once a write takes long, the next one
    waits ``ratio`` times as long (a clock the test moves)."""
    import torchtrack.io.track as export
    clock = [0.0]
    monkeypatch.setattr(export.time, "perf_counter", lambda: clock[0])
    writes, cost = [], [0.0]

    def write():
        writes.append(frame)
        clock[0] += cost[0]

    save = export.Autosave(every=5, ratio=10.0)
    for frame in range(1, 21):                    # 0.1 s a frame, writes free: every 5 frames
        clock[0] += 0.1
        save(write)
    assert writes == [5, 10, 15, 20]
    cost[0] = 2.0                                 # a write now takes 2 s: the next is 20 s after it
    for frame in range(21, 700):
        clock[0] += 0.1
        save(write)
    assert writes[4] == 25 and writes[5] - writes[4] == 200 and writes[6] - writes[5] == 200


def test_export_out_paths_and_frame_rates(track, tmp_path, capsys):   # issue 26 causes #1, #10, #12
    """Issue 26's export causes: --out in a folder that does not exist yet is written (its parents
    made); a folder, a symbolic link or a device where a file is wanted, a frame rate <= 0 and an
    empty track are one exit-2 line naming the path, and nothing is replaced."""
    import dataclasses
    write_track(tmp_path, track, bvh=False)
    deep = tmp_path / "new" / "deeper" / "walk.trc"
    assert main(["export", str(tmp_path), "--format", "trc", "--out", str(deep), "--quiet"]) == 0
    assert deep.is_file()
    (tmp_path / "afolder").mkdir()
    target = tmp_path / "kept.bvh"
    target.write_text("keep me")
    (tmp_path / "link.bvh").symlink_to(target)
    for out, says in ((tmp_path / "afolder", "is a folder"), (tmp_path / "link.bvh", "symbolic link"),
                      (Path("/dev/null"), "not a regular file")):
        assert main(["export", str(tmp_path), "--format", "bvh", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1, err
    assert target.read_text() == "keep me"
    for bad in (dataclasses.replace(track, fps=0.0), dataclasses.replace(track, fps=float("nan"))):
        with pytest.raises(InputError, match="frame rate"):
            export_track(bad, "trc", tmp_path / "x.trc")
    empty = dataclasses.replace(track, poses=track.poses[:0], joints=track.joints[:0], es=track.es[:0])
    with pytest.raises(InputError, match="no frames"):
        export_track(empty, "c3d", tmp_path / "x.c3d")


def test_json_written_is_strict(tmp_path):                            # issue 26 cause #7
    """NaN and inf (an ankle error without ground-truth ankles) are written as null: strict JSON
    that any reader takes."""
    from torchtrack.io.track import write_json_atomic
    write_json_atomic(tmp_path / "m.json", {"ankle_px_mean": float("nan"), "per_view": {"a": float("inf"), "b": 1.5},
                                             "frames": [1, float("-inf")]})
    text = (tmp_path / "m.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"ankle_px_mean": None, "per_view": {"a": None, "b": 1.5}, "frames": [1, None]}
