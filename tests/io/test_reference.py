"""Another tool's keypoints as a reference (``io.trc.read_reference``, ``metrics.reference_errors``,
``evaluate --reference``): marker names mapped to the 17 joints, the up axis detected, the units read."""
import json

import numpy as np
import pytest
import torch

from torchtrack.body.model import JOINT_NAMES, NUM_DOFS
from torchtrack.checks import InputError
from torchtrack.commands.cli import main
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Track
from torchtrack.io.trc import axes_to_world, map_markers, read_reference, write_trc
from torchtrack.metrics import reference_errors
from torchtrack.pipeline import track_sequence
from torchtrack.synth.synthesize import synthesize

F = 6


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A synthetic 2-view walk, its ground truth written as a TRC by torchtrack's writer, and a track."""
    root = tmp_path_factory.mktemp("reference")
    seq = Sequence.open(synthesize(root / "seq", frames=F, views=["vr03", "vr13"]))
    out = root / "out"
    out.mkdir()
    track = track_sequence(seq, ["vr03", "vr13"], TrackerConfig(), init="groundtruth", frames=range(F), out_dir=out)
    trc = write_trc(root / "truth.trc", seq.groundtruth, JOINT_NAMES, seq.fps)
    return seq, track, trc, out


def _truth_track(seq, first=0) -> Track:
    """A 'track' whose joints are the ground truth from frame ``first``."""
    joints = seq.groundtruth[first:].double()
    n = len(joints)
    return Track(seq.name, ["vr03"], seq.fps, {}, torch.zeros(n, NUM_DOFS), joints, torch.zeros(n, 1),
                 first_frame=first)


def test_own_trc_reads_back_as_the_truth(walk):
    seq, _, trc, _ = walk
    ref = read_reference(trc)
    assert ref.up == "+y" and ref.up_detected and ref.units == "m" and ref.unmapped == [] and ref.unused == []
    assert ref.markers["l_knee"] == "l_knee" and ref.markers["pelvis"] == "pelvis"
    torch.testing.assert_close(ref.joints, seq.groundtruth.double(), atol=1e-6, rtol=0, equal_nan=True)
    errors = reference_errors(_truth_track(seq, first=2), ref)            # frame offsets follow first_frame
    assert errors["frames"] == F - 2 and errors["overall"]["mean_mm"] < 0.01
    assert set(errors["per_joint"]) == set(JOINT_NAMES)


def test_track_errors_agree_with_groundtruth_metrics(walk):
    seq, track, trc, _ = walk
    errors = reference_errors(track, read_reference(trc))
    err = (track.joints.double() - seq.groundtruth.double()).norm(dim=-1) * 1000
    assert errors["per_joint"]["l_ankle"]["mean_mm"] == pytest.approx(float(err[:, JOINT_NAMES.index("l_ankle")]
                                                                               .mean()), abs=0.06)
    assert errors["overall"]["median_mm"] == pytest.approx(float(err.median()), abs=0.06)


def test_names_units_and_axes_of_other_tools(tmp_path, walk):
    """OpenCap's names (lateral and medial markers averaged, hip joint centres), millimetres, z up;
    unknown markers left unused, joints without a marker listed."""
    seq = walk[0]
    truth = seq.groundtruth.double().numpy()
    j = {n: truth[:, i] for i, n in enumerate(JOINT_NAMES)}
    off = np.array([0.0, 0.05, 0.0])                                     # lateral / medial, 5 cm either side
    markers = {"RHJC_study": j["r_hip"], "LHJC_study": j["l_hip"], "r_knee_study": j["r_knee"] - off,
               "r_mknee_study": j["r_knee"] + off, "L_knee_study": j["l_knee"] + off,
               "L_mknee_study": j["l_knee"] - off, "r_ankle_study": j["r_ankle"], "L_ankle_study": j["l_ankle"],
               "Neck": j["neck"], "C7_study": j["neck"]}
    rows = np.stack(list(markers.values()), 1) * 1000                   # (F, M, 3) mm, file axes = world (z up)
    lines = ["PathFileType\t4\t(X/Y/Z)\tcap.trc",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"60\t60\t{F}\t{len(markers)}\tmm\t60\t1\t{F}",
             "Frame#\tTime\t" + "\t\t\t".join(markers) + "\t\t\t",
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(len(markers))), ""]
    lines += ["\t".join([str(f + 1), f"{f / 60:.4f}", *(f"{x:.4f}" for x in rows[f].reshape(-1))]) for f in range(F)]
    path = tmp_path / "cap.trc"
    path.write_text("\n".join(lines) + "\n")
    ref = read_reference(path)
    assert ref.units == "mm" and ref.up == "+z" and ref.up_detected
    assert ref.markers["r_knee"] == "r_knee_study+r_mknee_study" and ref.markers["pelvis"] == "LHJC_study+RHJC_study"
    assert ref.unused == ["C7_study"] and "head" in ref.unmapped and "l_wrist" in ref.unmapped
    errors = reference_errors(_truth_track(seq), ref)
    assert errors["overall"]["mean_mm"] < 0.1 and "head" not in errors["per_joint"]
    flipped = read_reference(path, up="+y")                              # a wrong --up: large errors, not detected
    assert not flipped.up_detected and reference_errors(_truth_track(seq), flipped)["overall"]["mean_mm"] > 300


def test_marker_sets_map_where_unambiguous():
    body25b = ["RHip", "RKnee", "RAnkle", "RBigToe", "RSmallToe", "RHeel", "LHip", "LKnee", "LAnkle", "LBigToe",
               "LSmallToe", "LHeel", "Neck", "Head", "Nose", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow",
               "LWrist"]
    m = {j: [body25b[i] for i in idx] for j, idx in map_markers(body25b).items()}
    assert m["r_toe"] == ["RBigToe", "RSmallToe"] and m["pelvis"] == ["LHip", "RHip"] and m["head"] == ["Head"]
    assert len(m) == 17
    mediapipe = ["left_hip", "right_knee", "left_foot_index", "nose"]
    assert set(map_markers(mediapipe)) == {"l_hip", "r_knee", "l_toe"}
    plugin_gait = ["LFHD", "RFHD", "LBHD", "RBHD", "LKNE", "LANK", "LWRA", "LWRB", "LSHO", "LELB", "LTOE", "LASI"]
    m = {j: [plugin_gait[i] for i in idx] for j, idx in map_markers(plugin_gait).items()}
    assert m["head"] == ["LFHD", "RFHD", "LBHD", "RBHD"] and m["l_wrist"] == ["LWRA", "LWRB"]
    assert "pelvis" not in m and "r_knee" not in m
    for up in ("+x", "-x", "+y", "-y", "+z", "-z"):
        W = axes_to_world(up)
        axis = np.zeros(3)
        axis["xyz".index(up[1])] = 1.0 if up[0] == "+" else -1.0
        assert np.allclose(W @ W.T, np.eye(3)) and np.isclose(np.linalg.det(W), 1) and np.allclose(W @ axis, [0, 0, 1])


def test_evaluate_reference_on_the_command_line(walk, capsys):
    seq, _, trc, out = walk
    assert main(["evaluate", str(seq.path), str(out), "--reference", str(trc), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    ref = metrics["reference"]
    assert ref["up"] == "+y" and ref["frames"] == F and set(ref["per_joint"]) == set(JOINT_NAMES)
    assert ref["per_joint"]["l_ankle"]["median_mm"] < 30
    assert main(["evaluate", str(seq.path), str(out), "--up", "+y"]) == 2              # --up alone
    assert main(["evaluate", str(seq.path), str(out), "--reference", str(out / "none.trc")]) == 2
    bad = out.parent / "bad.trc"
    bad.write_text("PathFileType\t4\t(X/Y/Z)\tbad.trc\nDataRate\tUnits\n60\tfurlong\n")
    with pytest.raises(InputError, match="bad.trc"):
        read_reference(bad)
    capsys.readouterr()


def test_pose2sim_reference_of_p2s_balance(shared):
    path = shared / "recordings" / "p2s_balance" / "reference" / "balancing.trc"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    ref = read_reference(path)
    assert ref.up == "+y" and ref.up_detected and ref.units == "m" and ref.joints.shape == (100, 17, 3)
    assert ref.unmapped == [] and sorted(ref.unused) == ["LHeel", "Nose", "RHeel"]
    assert ref.markers["l_toe"] == "LBigToe+LSmallToe" and ref.markers["pelvis"] == "LHip+RHip"
    head, ankle = ref.joints[:, JOINT_NAMES.index("head")], ref.joints[:, JOINT_NAMES.index("r_ankle")]
    assert (head[:, 2] - ankle[:, 2]).mean() > 1.2                       # z up in torchtrack's world
    assert 0 < float(ref.joints[..., 2].nanmean()) < 1.2 and float(ref.joints[:, :, 2].min()) > -0.1   # on the floor
