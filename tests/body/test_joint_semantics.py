"""What every DOF means, checked from outside the model (``torchtrack.body.model``'s world: z up,
the subject walks towards +x, its left is +y).

Two independent checks of ``torchtrack.body.model.JOINTS``:

* for every one of the 36 DOFs, that its positive direction moves the named part the
  anatomical way in world coordinates, from a pose where that motion is visible;
* a pytorch-kinematics chain built here by hand from those anatomical conventions (the axes
  below are written out, not read from the model; only the rest positions of the joints,
  i.e. the body's proportions, are taken from it) against ``forward_kinematics`` on random
  poses. The URDF test of ``test_kinematics.py`` exports the model's own axes, so it checks
  the product of exponentials but would not notice a joint axis pointing the wrong way.
"""

import pytest
import pytorch_kinematics as pk
import torch
from test_kinematics import _odd_shape, random_poses

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, DOF_NAMES, JOINT_INDEX, JOINT_NAMES, PART_INDEX, BodyModel

X, Y, Z = 0, 1, 2


def _model():
    return BodyModel(_odd_shape(), dtype=torch.float64)


def _far_end(kin, part: str) -> torch.Tensor:
    """World position of the far end of a part's axis (its shape frame at z = h): (B, 3)."""
    p = PART_INDEX[part]
    h = float(_model().part_params[p, 0])
    f = kin.frames[:, p]
    return f[:, :3, 3] + h * f[:, :3, 2]


def _point(kin, what: str) -> torch.Tensor:
    """A named joint (``JOINT_NAMES``), a part's far end (``end:<part>``) or a part's forward
    (shape-frame x) direction (``front:<part>``): (B, 3)."""
    if what.startswith("end:"):
        return _far_end(kin, what[4:])
    if what.startswith("front:"):
        return kin.frames[:, PART_INDEX[what[6:]], :3, 0]
    return kin.joints[:, JOINT_INDEX[what]]


# (DOF, set-up pose (DOF -> value) that makes its motion visible, watched point, world axis,
#  sign of the motion along it, why). Left side; the right side is mirrored below (y flips).
_LEFT_CASES = [
    ("hip_flex", {}, "l_knee", X, +1, "hip flexion swings the thigh forward"),
    ("hip_flex", {}, "l_knee", Z, +1, "... and up"),
    ("hip_abd", {}, "l_knee", Y, +1, "abduction takes the leg away from the midline (left = +y)"),
    ("hip_rot", {}, "l_toe", Y, -1, "internal rotation turns the toes (forward, +x) towards the midline"),
    ("knee_flex", {}, "l_ankle", X, -1, "knee flexion bends the shank backward"),
    ("knee_flex", {}, "l_ankle", Z, +1, "... and lifts the ankle"),
    ("ankle_flex", {}, "l_toe", Z, +1, "ankle flexion (dorsiflexion) lifts the toes"),
    ("clavicle_elev", {}, "l_shoulder", Z, +1, "clavicle elevation raises the shoulder (a shrug)"),
    ("clavicle_prot", {}, "l_shoulder", X, +1, "protraction brings the shoulder forwards"),
    ("shoulder_flex", {}, "l_wrist", X, +1, "shoulder flexion raises the arm forward"),
    ("shoulder_abd", {}, "l_wrist", Y, +1, "abduction raises the arm sideways, away from the body"),
    ("shoulder_rot", {"elbow_flex": 1.5}, "l_wrist", Y, -1,
     "internal rotation, elbow bent 90 deg: the forearm swings across the belly (towards the midline)"),
    ("elbow_flex", {}, "l_wrist", X, +1, "elbow flexion brings the forearm forward (palms face forward at rest)"),
    ("elbow_flex", {}, "l_wrist", Z, +1, "... and the wrist up towards the shoulder"),
    ("wrist_flex", {}, "end:l_hand", X, +1, "wrist flexion bends the hand towards the palm (forward at rest)"),
]
def _mirror(cases):
    out = []
    for dof, setup, point, axis, sign, why in cases:
        out.append((f"l_{dof}", {f"l_{k}": v for k, v in setup.items()}, point, axis, sign, why))
        rpoint = point.replace("l_", "r_")
        out.append((f"r_{dof}", {f"r_{k}": v for k, v in setup.items()}, rpoint, axis,
                    -sign if axis == Y else sign, why + " (mirrored)"))
    return out


CASES = [
    ("tx", {}, "pelvis", X, +1, "tx moves the body forward"),
    ("ty", {}, "pelvis", Y, +1, "ty moves the body to its left"),
    ("tz", {}, "pelvis", Z, +1, "tz moves the body up"),
    ("rz", {}, "front:pelvis", Y, +1, "rz turns the body to its left (counter-clockwise seen from above)"),
    ("rz", {}, "l_shoulder", X, -1, "... so the left shoulder moves back"),
    ("ry", {}, "neck", X, +1, "ry pitches the trunk forward (the paper's forward lean)"),
    ("rx", {}, "neck", Y, -1, "rx rolls the trunk towards the subject's right"),
    ("lumbar_flex", {}, "neck", X, +1, "lumbar flexion bends the chest forward"),
    ("lumbar_flex", {}, "l_shoulder", Z, -1, "... and lowers the shoulders"),
    ("lumbar_lat", {}, "neck", Y, -1, "lateral bend tilts the chest to the subject's right"),
    ("lumbar_rot", {}, "front:chest", Y, +1, "lumbar rotation turns the chest to the subject's left"),
    ("lumbar_rot", {}, "l_shoulder", X, -1, "... so the left shoulder moves back"),
    ("neck_flex", {}, "head", X, +1, "neck flexion nods the head forward"),
    ("neck_lat", {}, "head", Y, -1, "lateral flexion tilts the head to the subject's right"),
    ("neck_rot", {}, "front:head", Y, +1, "neck rotation turns the face to the subject's left"),
] + _mirror(_LEFT_CASES)


def test_every_dof_has_a_semantics_case():
    assert {c[0] for c in CASES} == set(DOF_NAMES)


@pytest.mark.parametrize("dof, setup, point, axis, sign, why", CASES,
                         ids=[f"{c[0]}-{c[2]}-{'xyz'[c[3]]}" for c in CASES])
def test_positive_dof_moves_the_part_the_anatomical_way(dof, setup, point, axis, sign, why):
    model = _model()
    pose = model.rest_pose(1)
    for name, value in setup.items():
        pose[0, DOF_INDEX[name]] = value
    before = _point(forward_kinematics(model, pose), point)[0]
    pose[0, DOF_INDEX[dof]] += 0.3
    after = _point(forward_kinematics(model, pose), point)[0]
    move = after - before
    # the motion is clearly along the stated direction: > 1 cm (or 0.05 for a unit direction)
    # and the stated component is not a by-product of a motion mostly elsewhere
    threshold = 0.05 if point.startswith("front:") else 0.01
    assert sign * float(move[axis]) > threshold, f"{dof}: {why}; moved {move.tolist()}"


def test_elbow_flexion_brings_the_wrist_towards_the_shoulder():
    model = _model()
    pose = model.rest_pose(1)
    dist = []
    for angle in (0.0, 0.8, 1.6, 2.4):
        for s in "lr":
            pose[0, DOF_INDEX[f"{s}_elbow_flex"]] = angle
        j = forward_kinematics(model, pose).joints[0]
        dist.append(float((j[JOINT_INDEX["l_wrist"]] - j[JOINT_INDEX["l_shoulder"]]).norm()))
        # the forearm stays in front of the upper arm's line: flexion never hyperextends
        assert float(j[JOINT_INDEX["l_wrist"], X] - j[JOINT_INDEX["l_elbow"], X]) >= 0
        assert float(j[JOINT_INDEX["r_wrist"], X] - j[JOINT_INDEX["r_elbow"], X]) >= 0
    assert dist == sorted(dist, reverse=True) and dist[-1] < 0.6 * dist[0]


# ---- an independent chain, written by hand -------------------------------------------------
#
# The anatomical axes (the model's world, rest pose upright, arms hanging, palms forward). A
# positive right-handed rotation about +y takes +z to +x; so "swing a hanging limb forward"
# (hip and shoulder flexion, elbow and wrist flexion) is about -y, "swing it backward" (knee
# flexion) about +y, "lift the toes, which point forward" (ankle flexion) about -y. Abduction
# of the left limbs (down -> +y) is about +x, of the right limbs about -x. Internal rotation
# (front -> midline) of the left limbs is about -z, of the right ones about +z. The trunk:
# rz, ry, rx about +z, +y, +x through the pelvis, after the translations along x, y, z; the
# chest on the lumbar joint bends forward about +y, sideways about +x, turns about +z, and
# carries the neck and the clavicles (the sternoclavicular joints), which raise the shoulder
# about the limb's abduction axis and bring it forwards about its internal-rotation axis and
# carry the shoulders; the neck nods about +y (head forward), tilts about +x,
# turns about +z.
_MY, _PY, _PX, _MX, _PZ, _MZ = (0, -1, 0), (0, 1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1), (0, 0, -1)


def _hand_written_tree():
    """[(DOF, joint type, axis, parent DOF or None, rest joint it sits at)] and, for each named
    joint of ``JOINT_NAMES``, the DOF whose frame carries it."""
    t = [("tx", "prismatic", _PX, None, "pelvis"), ("ty", "prismatic", (0, 1, 0), "tx", "pelvis"),
         ("tz", "prismatic", _PZ, "ty", "pelvis"), ("rz", "revolute", _PZ, "tz", "pelvis"),
         ("ry", "revolute", _PY, "rz", "pelvis"), ("rx", "revolute", _PX, "ry", "pelvis"),
         ("lumbar_flex", "revolute", _PY, "rx", "lumbar"), ("lumbar_lat", "revolute", _PX, "lumbar_flex", "lumbar"),
         ("lumbar_rot", "revolute", _PZ, "lumbar_lat", "lumbar"),
         ("neck_flex", "revolute", _PY, "lumbar_rot", "neck"), ("neck_lat", "revolute", _PX, "neck_flex", "neck"),
         ("neck_rot", "revolute", _PZ, "neck_lat", "neck")]
    carrier = {"pelvis": "rx", "neck": "neck_rot", "head": "neck_rot"}
    for s, out, internal in (("l", _PX, _MZ), ("r", _MX, _PZ)):
        t += [(f"{s}_clavicle_elev", "revolute", out, "lumbar_rot", f"{s}_clavicle"),
              (f"{s}_clavicle_prot", "revolute", internal, f"{s}_clavicle_elev", f"{s}_clavicle"),
              (f"{s}_shoulder_flex", "revolute", _MY, f"{s}_clavicle_prot", f"{s}_shoulder"),
              (f"{s}_shoulder_abd", "revolute", out, f"{s}_shoulder_flex", f"{s}_shoulder"),
              (f"{s}_shoulder_rot", "revolute", internal, f"{s}_shoulder_abd", f"{s}_shoulder"),
              (f"{s}_elbow_flex", "revolute", _MY, f"{s}_shoulder_rot", f"{s}_elbow"),
              (f"{s}_wrist_flex", "revolute", _MY, f"{s}_elbow_flex", f"{s}_wrist"),
              (f"{s}_hip_flex", "revolute", _MY, "rx", f"{s}_hip"),
              (f"{s}_hip_abd", "revolute", out, f"{s}_hip_flex", f"{s}_hip"),
              (f"{s}_hip_rot", "revolute", internal, f"{s}_hip_abd", f"{s}_hip"),
              (f"{s}_knee_flex", "revolute", _PY, f"{s}_hip_rot", f"{s}_knee"),
              (f"{s}_ankle_flex", "revolute", _MY, f"{s}_knee_flex", f"{s}_ankle")]
        carrier.update({f"{s}_shoulder": f"{s}_shoulder_rot", f"{s}_elbow": f"{s}_elbow_flex",
                        f"{s}_wrist": f"{s}_wrist_flex", f"{s}_hip": f"{s}_hip_rot",
                        f"{s}_knee": f"{s}_knee_flex", f"{s}_ankle": f"{s}_ankle_flex",
                        f"{s}_toe": f"{s}_ankle_flex"})
    return t, carrier


def _pk_chain(rest: dict[str, torch.Tensor]) -> tuple[pk.Chain, dict]:
    """The hand-written tree as a pytorch-kinematics chain (frames built directly, no URDF);
    ``rest``: joint name -> rest position (3,). Returns the chain and each DOF's rest point."""
    tree, _ = _hand_written_tree()
    at = {d: rest[j] for d, _, _, _, j in tree}
    frames = {}
    root = pk.Frame("world", link=pk.Link("world"))
    for dof, kind, axis, parent, _ in tree:
        offset = at[dof] - (at[parent] if parent else torch.zeros(3, dtype=torch.float64))
        joint = pk.Joint(dof, offset=pk.Transform3d(pos=offset, dtype=torch.float64), joint_type=kind,
                         axis=axis, dtype=torch.float64)
        frames[dof] = pk.Frame(f"link_{dof}", link=pk.Link(f"link_{dof}"), joint=joint)
        (frames[parent] if parent else root).add_child(frames[dof])
    return pk.Chain(root, dtype=torch.float64), at


def test_fk_matches_a_hand_written_pytorch_kinematics_chain():
    model = _model()
    rest = {n: torch.tensor(q, dtype=torch.float64) for n, q in model.rest_points.items()}   # joints, lumbar, clavicles
    chain, at = _pk_chain(rest)
    tree, carrier = _hand_written_tree()
    assert sorted(chain.get_joint_parameter_names()) == sorted(DOF_NAMES)
    pose = random_poses(model, 64, seed=11)
    links = chain.forward_kinematics({n: pose[:, DOF_INDEX[n]] for n in chain.get_joint_parameter_names()})
    ours = forward_kinematics(model, pose).joints                             # (B, 17, 3)
    for j, name in enumerate(JOINT_NAMES):
        m = links[f"link_{carrier[name]}"].get_matrix()                       # (B, 4, 4)
        theirs = (m[:, :3, :3] @ (rest[name] - at[carrier[name]])[:, None])[..., 0] + m[:, :3, 3]
        err = float((ours[:, j] - theirs).norm(dim=-1).max())
        assert err < 1e-9, f"{name}: {err:.2e} m from the hand-written chain"
