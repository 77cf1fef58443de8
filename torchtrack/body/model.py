"""The body model (after the paper's §3): 15 rigid parts on a tree of revolute joints.

Frames and conventions (stated once; every other module refers here):

* World: metres, right-handed, z up, floor at z = 0; the subject faces +x, its left is +y.
* Rest pose: standing upright, facing +x, arms hanging, pelvis at the world origin. At rest
  every joint axis is a world axis through the joint's rest position, so each joint is a
  twist built from those two vectors (paper eq. 3).
* Pose: a tensor ``(B, 36)`` of all degrees of freedom in ``DOF_NAMES`` order (angles in
  radians, translations in metres). A ``DofSet`` picks the columns that are optimized; the
  others keep their values.
* Root: ``tx ty tz`` are prismatic along world x, y, z; ``rz ry rx`` rotate about axes
  through the pelvis (product order T(tx) T(ty) T(tz) R_z R_y R_x).
* Trunk: the paper's one rigid torso is two frusta here, the pelvis (on the root) and the
  chest (on the ``lumbar`` joint, ``LUMBAR_HEIGHT`` of the torso's length above the pelvis),
  cut from the one frustum the paper's torso is: with the lumbar angles at 0 their union is
  that torso. The neck and the shoulders hang from the chest. ``MODELS``: the paper's body
  keeps the lumbar angles at 0 (no DOF set frees them), the bending and the articulated body
  free them in their whole-body sets (``DofSet.named``).
* Shoulder girdle: each shoulder joint hangs from a ``clavicle`` joint on the chest (the
  sternoclavicular joint, ``CLAVICLE_INSET`` of the shoulders' half width from the midline at
  the shoulders' height), whose elevation raises the shoulder and protraction brings it
  forwards, rotating it about that joint. The clavicle moves no part of its own (no link
  geometry); the paper's and the bending body keep it at 0, the articulated body frees it with
  the arms.
* Three-DOF joints are three revolute twists in the order flexion, abduction, rotation
  (the paper limits each of these Euler angles separately). Signs: flexion brings a limb
  forward (knee and elbow: bends them; ankle: toes up), abduction takes a limb away from
  the midline, rotation is internal for the hips.
* Shapes: each part is drawn in its *shape frame* ``M_p`` (rest, world) whose z axis runs
  along the part. A frustum spans z in [0, h] with semi-axes (a, b) along x and y at z = 0,
  scaled by the magnification m at z = h; the head is an ellipsoid with semi-axes
  (a, b, c) centred at the shape-frame origin.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from torchtrack.body.twists import exp_terms, prismatic_twist, revolute_twist

PART_NAMES = [
    "pelvis", "chest", "head",
    "l_upper_arm", "r_upper_arm", "l_lower_arm", "r_lower_arm", "l_hand", "r_hand",
    "l_thigh", "r_thigh", "l_calf", "r_calf", "l_foot", "r_foot",
]
PART_INDEX = {n: i for i, n in enumerate(PART_NAMES)}
#: The trunk's parts, bottom to top: one frustum cut at the lumbar joint (module docstring).
TRUNK_PARTS = ("pelvis", "chest")
ELLIPSOID_PARTS = ("head",)

JOINT_NAMES = [
    "pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe",
    "neck", "head", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
]
JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}
#: The legs' joints of ``JOINT_NAMES`` without their ``l_``/``r_`` side: what swaps when the legs do.
LEG_JOINTS = ("hip", "knee", "ankle", "toe")
LIMB_JOINTS = ["l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
               "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist"]

_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_NX, _NY, _NZ = (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)
_INF = math.inf

#: The bodies that can be tracked: ``paper``, the paper's rigid torso (the lumbar and clavicle
#: angles stay 0); ``bending``, whose trunk bends at the lumbar joint; ``articulated``, which
#: bends so, moves its shoulders with the shoulder girdle, and whose shape fit gives forearms
#: and hands their own factors (``body.shape.ARM_DETAIL_MODELS``).
MODELS = ("paper", "bending", "articulated")
DEFAULT_MODEL = "paper"
LUMBAR_DOFS = ("lumbar_flex", "lumbar_lat", "lumbar_rot")
#: The lumbar joint's height above the pelvis, as a fraction of ``torso_length`` (pelvis to
#: neck): about the fourth lumbar vertebra, where most of the trunk's flexion happens.
LUMBAR_HEIGHT = 0.2
#: The shoulder girdle's DOFs (module docstring), freed by the articulated body only.
GIRDLE_DOFS = ("l_clavicle_elev", "l_clavicle_prot", "r_clavicle_elev", "r_clavicle_prot")
#: The sternoclavicular joints' distance from the midline, as a fraction of ``shoulder_half_width``.
CLAVICLE_INSET = 0.15
#: The DOFs the paper's body keeps at 0.
BENDING_DOFS = LUMBAR_DOFS + GIRDLE_DOFS


def initialization_model(model: str) -> str:
    """The body model of ``MODELS`` that initializes (the automatic search and the body fit) a
    track of the body ``model``: the articulated body's clavicles stay at rest until tracking.
    Free there, they let the searches and the body fit trade the shoulders against the legs
    (dev_walk1's ankles 1.5 -> 2.1 px, experiments/shoulders_forearms.md)."""
    return "bending" if model == "articulated" else model


@dataclass(frozen=True)
class Joint:
    """A joint of the tree: the part it moves (None: a joint that moves only the joints below
    it, the clavicle), its parent joint, its rest position (a point of ``_rest_joints``) and its
    degrees of freedom (name, axis, lower, upper)."""
    name: str
    part: str | None
    parent: str | None
    at: str
    dofs: tuple


def _side(s: str, left_axis, right_axis):
    return left_axis if s == "l" else right_axis


def _build_joints() -> list[Joint]:
    joints = [
        Joint("root", "pelvis", None, "pelvis", (
            ("tx", ("prismatic", _X), -_INF, _INF), ("ty", ("prismatic", _Y), -_INF, _INF),
            ("tz", ("prismatic", _Z), -_INF, _INF), ("rz", ("revolute", _Z), -_INF, _INF),
            ("ry", ("revolute", _Y), -_INF, _INF), ("rx", ("revolute", _X), -_INF, _INF))),
        # flexion bends the chest forward, lateral bend tilts it to the right (as the neck's),
        # rotation turns it to the left
        Joint("lumbar", "chest", "root", "lumbar", (
            ("lumbar_flex", ("revolute", _Y), -0.5, 0.9), ("lumbar_lat", ("revolute", _X), -0.5, 0.5),
            ("lumbar_rot", ("revolute", _Z), -0.5, 0.5))),
        Joint("neck", "head", "lumbar", "neck", (
            ("neck_flex", ("revolute", _Y), -0.8, 0.8), ("neck_lat", ("revolute", _X), -0.6, 0.6),
            ("neck_rot", ("revolute", _Z), -1.2, 1.2))),
    ]
    for s in "lr":
        joints += [
            # elevation raises the shoulder (7 cm at the limit), protraction brings it
            # forwards (6 cm), retraction back
            Joint(f"{s}_clavicle", None, "lumbar", f"{s}_clavicle", (
                (f"{s}_clavicle_elev", ("revolute", _side(s, _X, _NX)), -0.2, 0.5),
                (f"{s}_clavicle_prot", ("revolute", _side(s, _NZ, _Z)), -0.4, 0.4))),
            Joint(f"{s}_shoulder", f"{s}_upper_arm", f"{s}_clavicle", f"{s}_shoulder", (
                (f"{s}_shoulder_flex", ("revolute", _NY), -1.2, 3.0),
                (f"{s}_shoulder_abd", ("revolute", _side(s, _X, _NX)), -0.3, 3.0),
                (f"{s}_shoulder_rot", ("revolute", _side(s, _NZ, _Z)), -1.5, 1.5))),
            Joint(f"{s}_elbow", f"{s}_lower_arm", f"{s}_shoulder", f"{s}_elbow", (
                (f"{s}_elbow_flex", ("revolute", _NY), 0.0, 2.6),)),
            Joint(f"{s}_wrist", f"{s}_hand", f"{s}_elbow", f"{s}_wrist", (
                (f"{s}_wrist_flex", ("revolute", _NY), -1.2, 1.2),)),
        ]
    for s in "lr":
        joints += [
            # hip flexion up to 2.4 rad: in the paper's body the torso is rigid, so the angle between
            # it and the thigh includes the lumbar spine's flexion (high knee raises reach past a
            # tighter limit)
            Joint(f"{s}_hip", f"{s}_thigh", "root", f"{s}_hip", (
                (f"{s}_hip_flex", ("revolute", _NY), -0.7, 2.4),
                (f"{s}_hip_abd", ("revolute", _side(s, _X, _NX)), -0.5, 0.8),
                (f"{s}_hip_rot", ("revolute", _side(s, _NZ, _Z)), -0.8, 0.8))),
            Joint(f"{s}_knee", f"{s}_calf", f"{s}_hip", f"{s}_knee", (
                (f"{s}_knee_flex", ("revolute", _Y), 0.0, 2.6),)),
            Joint(f"{s}_ankle", f"{s}_foot", f"{s}_knee", f"{s}_ankle", (
                (f"{s}_ankle_flex", ("revolute", _NY), -0.9, 0.7),)),
        ]
    return joints


JOINTS = _build_joints()
DOF_NAMES = [d[0] for j in JOINTS for d in j.dofs]
DOF_INDEX = {n: i for i, n in enumerate(DOF_NAMES)}
NUM_DOFS = len(DOF_NAMES)

#: Which joint of ``JOINT_NAMES`` moves with which part.
JOINT_PART = {
    "pelvis": "pelvis", "l_hip": "l_thigh", "r_hip": "r_thigh", "l_knee": "l_calf",
    "r_knee": "r_calf", "l_ankle": "l_foot", "r_ankle": "r_foot", "l_toe": "l_foot",
    "r_toe": "r_foot", "neck": "head", "head": "head", "l_shoulder": "l_upper_arm",
    "r_shoulder": "r_upper_arm", "l_elbow": "l_lower_arm", "r_elbow": "r_lower_arm",
    "l_wrist": "l_hand", "r_wrist": "r_hand",
}


DEFAULT_DOF_SET = "gait"
DOF_SETS = ("walk", "gait", "gait_feet", "gait_rot", "legs", "body", "full")


def default_dof_set(views: int) -> str:
    """The DOF set tracked by default with this many views: ``body`` from three views on (the
    whole body, staged), ``gait_feet`` with two: two views do not constrain the hip rotation
    (with it, in ``gait_rot`` or ``body``, the legs swap where they cross), and the feet keep
    the calves out of the shoes, which ``gait`` lets them reach into (README, Accuracy)."""
    return "body" if views >= 3 else "gait_feet"


@dataclass(frozen=True)
class DofSet:
    """The degrees of freedom that are optimized, and the parts that are fitted.

    ``walk`` is the paper's 7-DOF model of §6 (translation, hip and knee flexion) with its six
    components (torso: pelvis and chest, head, thighs, calves). ``gait`` adds hip ab/adduction,
    which walks that place the feet off straight lines need (9 DOFs, the same parts);
    ``gait_rot`` adds hip rotation, which turned-out feet and raised knees need, but which two
    views do not constrain (11 DOFs); ``gait_feet`` adds the ankles with the feet to ``gait``
    (11 DOFs, 9 parts; the default with two views); ``legs`` adds the ankles with the feet to
    ``gait_rot`` (13 DOFs, 9 parts);
    ``body`` tracks the whole visible body (26 DOFs, all 15 parts; 29 with the bending body's
    lumbar angles, 33 with the articulated body's clavicles too) in two ``stages`` solved one
    after the other in each Gauss-Newton iteration (``torchtrack.fit.stages``): the trunk and
    legs (translation, trunk orientation, the lumbar angles of a body that bends, hips, knees,
    from the pelvis, chest, head, thighs and calves), then, given them, the head, arms and
    feet (neck flexion and tilt, the articulated body's clavicles, shoulders, elbows, ankles,
    from the head, arms, hands and feet); the neck's rotation and the wrists stay as
    initialized;
    ``full`` frees every DOF the body ``model`` moves (the paper's: all but ``BENDING_DOFS``)
    and uses all 15 parts.
    """
    name: str
    dofs: tuple
    parts: tuple
    stages: tuple = ()

    @property
    def indices(self) -> list[int]:
        return [DOF_INDEX[d] for d in self.dofs]

    @property
    def part_indices(self) -> list[int]:
        return [PART_INDEX[p] for p in self.parts]

    @staticmethod
    def named(name: str, model: str = DEFAULT_MODEL) -> "DofSet":
        """The DOF set ``name`` of ``DOF_SETS`` for the body ``model`` of ``MODELS``."""
        if model not in MODELS:
            raise ValueError(f"unknown body model {model!r} (expected one of {', '.join(MODELS)})")
        lumbar = LUMBAR_DOFS if model in ("bending", "articulated") else ()
        girdle = GIRDLE_DOFS if model == "articulated" else ()
        walk = ("tx", "ty", "tz", "l_hip_flex", "r_hip_flex", "l_knee_flex", "r_knee_flex")
        six = ("pelvis", "chest", "head", "l_thigh", "r_thigh", "l_calf", "r_calf")
        if name == "walk":
            return DofSet("walk", walk, six)
        if name == "gait":
            return DofSet("gait", walk + ("l_hip_abd", "r_hip_abd"), six)
        if name == "gait_feet":
            return DofSet("gait_feet", walk + ("l_hip_abd", "r_hip_abd", "l_ankle_flex", "r_ankle_flex"),
                          six + ("l_foot", "r_foot"))
        gait_rot = DofSet("gait_rot", walk + ("l_hip_abd", "r_hip_abd", "l_hip_rot", "r_hip_rot"), six)
        if name == "gait_rot":
            return gait_rot
        if name == "legs":
            return DofSet("legs", gait_rot.dofs + ("l_ankle_flex", "r_ankle_flex"), six + ("l_foot", "r_foot"))
        if name == "body":
            trunk = DofSet("body:trunk", ("tx", "ty", "tz", "rz", "ry", "rx") + lumbar + gait_rot.dofs[3:], six)
            ends = DofSet("body:ends", ("neck_flex", "neck_lat") + girdle + tuple(
                f"{s}_{d}" for d in ("shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow_flex", "ankle_flex")
                for s in "lr"),
                ("head", "l_upper_arm", "r_upper_arm", "l_lower_arm", "r_lower_arm", "l_hand", "r_hand",
                 "l_foot", "r_foot"))
            dofs = [d for d in DOF_NAMES if d in trunk.dofs + ends.dofs]
            return DofSet("body", tuple(dofs), tuple(PART_NAMES), (trunk, ends))
        if name == "full":
            free = lumbar + girdle
            return DofSet("full", tuple(d for d in DOF_NAMES if d in free or d not in BENDING_DOFS), tuple(PART_NAMES))
        raise ValueError(f"unknown DOF set {name!r} (expected one of {', '.join(DOF_SETS)})")


# Anthropometric ratios of body height H (after Drillis & Contini / Winter, "Biomechanics and
# Motor Control of Human Movement", Fig. 4.1), and girths as fractions of H.
_LENGTH_RATIOS = {
    "torso_length": 0.28, "hip_half_width": 0.052,
    "shoulder_half_width": 0.105, "shoulder_drop": 0.0, "neck_to_head": 0.10,
    "upper_arm_length": 0.172, "lower_arm_length": 0.157,
    "hand_length": 0.063,     # wrist to the tip of a relaxed hand, fingers curled (open: 0.108)
    "thigh_length": 0.245, "calf_length": 0.246, "ankle_to_toe": 0.085,
    "ankle_height": 0.0435,   # ankle joint above the sole: the toe tip 16 deg below the ankle
    "torso_top": 0.025,       # the torso's top above the neck joint: the shoulders' tops (acromion,
                              # trapezius) lie above the shoulder joints' centres
}
_GIRTH_RATIOS = {  # (a: front-back, b: lateral, m: far-end magnification)
    "torso": (0.06, 0.085, 1.1), "upper_arm": (0.026, 0.026, 0.8), "lower_arm": (0.022, 0.022, 0.7),
    "hand": (0.012, 0.026, 0.8), "thigh": (0.045, 0.043, 0.62), "calf": (0.031, 0.029, 0.6),
    "foot": (0.02, 0.025, 0.7),
}
_HEAD_RATIOS = (0.058, 0.05, 0.068)
#: The kinds of part whose girths the shape dictionary holds (``<kind>_a`` ...): the trunk's two
#: parts share ``torso``'s.
GIRTH_KINDS = tuple(_GIRTH_RATIOS) + ("head",)
#: The shape keys that scale with the body's height but are not segment lengths.
GIRTH_KEYS = frozenset([f"{p}_{k}" for p in _GIRTH_RATIOS for k in "ab"] + ["head_a", "head_b", "head_c"])


def standing_pelvis_height(shape: dict[str, float]) -> float:
    """Height of the hip joints when standing: the legs plus the ankle's height above the sole."""
    return shape["thigh_length"] + shape["calf_length"] + _ankle_height(shape)


def _ankle_height(shape: dict[str, float]) -> float:
    """``ankle_height``; bodies saved before it existed had the toe tip 16 deg below the ankle."""
    if "ankle_height" in shape:
        return shape["ankle_height"]
    return shape["ankle_to_toe"] * math.sin(0.28) + shape["foot_a"]


def height_from_legs(thigh: float, calf: float) -> float:
    """Body height whose anthropometric thigh and calf lengths add up to thigh + calf."""
    return (thigh + calf) / (_LENGTH_RATIOS["thigh_length"] + _LENGTH_RATIOS["calf_length"])


def default_shape(height: float = 1.75) -> dict[str, float]:
    """Segment dimensions (metres) of a body of the given height from anthropometric ratios.

    Keys: the lengths of ``_LENGTH_RATIOS``, ``<part>_a``, ``<part>_b``, ``<part>_m`` for
    each frustum part type, ``head_a``, ``head_b``, ``head_c`` and ``height``."""
    shape = {k: r * height for k, r in _LENGTH_RATIOS.items()}
    for part, (a, b, m) in _GIRTH_RATIOS.items():
        shape[f"{part}_a"], shape[f"{part}_b"], shape[f"{part}_m"] = a * height, b * height, m
    shape["head_a"], shape["head_b"], shape["head_c"] = (r * height for r in _HEAD_RATIOS)
    shape["height"] = height
    shape["pelvis_height"] = standing_pelvis_height(shape)
    return shape


def _rest_joints(shape: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """Rest positions (pelvis at the origin) of the 17 named joints of ``JOINT_NAMES`` and of
    ``lumbar`` and ``l_clavicle`` / ``r_clavicle``, the lumbar and sternoclavicular joints (not
    among them: no skeleton's ground truth or export has them)."""
    s = shape
    pts = {"pelvis": (0.0, 0.0, 0.0), "neck": (0.0, 0.0, s["torso_length"]),
           "lumbar": (0.0, 0.0, LUMBAR_HEIGHT * s["torso_length"])}
    pts["head"] = (0.0, 0.0, s["torso_length"] + s["neck_to_head"])
    # the sole (the foot's underside, foot_a below the toe tip) lies ankle_height below the ankle
    drop = _ankle_height(s) - s["foot_a"]
    toe_x = math.sqrt(max(s["ankle_to_toe"] ** 2 - drop ** 2, (0.5 * s["ankle_to_toe"]) ** 2))
    for side, sign in (("l", 1.0), ("r", -1.0)):
        y_hip, y_sh = sign * s["hip_half_width"], sign * s["shoulder_half_width"]
        z_sh = s["torso_length"] - s["shoulder_drop"]
        pts[f"{side}_hip"] = (0.0, y_hip, 0.0)
        pts[f"{side}_knee"] = (0.0, y_hip, -s["thigh_length"])
        z_ankle = -s["thigh_length"] - s["calf_length"]
        pts[f"{side}_ankle"] = (0.0, y_hip, z_ankle)
        pts[f"{side}_toe"] = (toe_x, y_hip, z_ankle - drop)
        pts[f"{side}_shoulder"] = (0.0, y_sh, z_sh)
        pts[f"{side}_clavicle"] = (0.0, CLAVICLE_INSET * y_sh, z_sh)
        pts[f"{side}_elbow"] = (0.0, y_sh, z_sh - s["upper_arm_length"])
        pts[f"{side}_wrist"] = (0.0, y_sh, z_sh - s["upper_arm_length"] - s["lower_arm_length"])
    return pts


def _frame(origin, z_axis, x_hint) -> list[list[float]]:
    """A rest shape frame (4 x 4, rows) with the given origin, z along ``z_axis``, x near
    ``x_hint`` (in Python floats: as small tensor ops, the frames dominated a model's construction)."""
    norm = lambda v: math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    n = norm(z_axis)
    z = [c / n for c in z_axis]
    dot = x_hint[0] * z[0] + x_hint[1] * z[1] + x_hint[2] * z[2]
    x = [h - dot * c for h, c in zip(x_hint, z)]
    n = norm(x)
    x = [c / n for c in x]
    y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]]
    return [[x[i], y[i], z[i], float(origin[i])] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]


def _shape_frames(shape: dict[str, float], pts) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest shape frames (P, 4, 4) and shape parameters (P, 4) = (h, a, b, m) per part; for the
    head (an ellipsoid) the row holds (c, a, b, 1) with c the vertical semi-axis."""
    s = shape
    frames, params = [], []
    for name in PART_NAMES:
        kind = name[2:] if name[1] == "_" else name
        if name in ("pelvis", "chest"):
            # the trunk: one frustum (the paper's torso) cut at the lumbar joint. The pelvis and
            # buttocks reach below the hip joints, the shoulders' tops above the neck joint
            # (``torso_top``; bodies saved before it have none): the frustum runs from ``below``
            # under the pelvis to ``top`` over the neck, widening at the same rate as one ending
            # at the neck, whose outline below the neck it keeps
            below = 0.25 * s["torso_length"]
            h = pts["neck"][2] + below                                  # bottom to neck
            top = s.get("torso_top", 0.0)
            cut = pts["lumbar"][2] + below                              # bottom to the lumbar joint
            widen = lambda z: 1 + (s["torso_m"] - 1) * z / h            # girth factor at z above the bottom
            if name == "pelvis":
                frames.append(_frame((0.0, 0.0, -below), _Z, _X))
                params.append((cut, s["torso_a"], s["torso_b"], widen(cut)))
            else:
                frames.append(_frame(pts["lumbar"], _Z, _X))
                params.append((h + top - cut, widen(cut) * s["torso_a"], widen(cut) * s["torso_b"],
                               widen(h + top) / widen(cut)))
            continue
        if name == "head":
            o = pts["head"]
            h = s["head_c"]
            frames.append(_frame(o, _Z, _X))
        elif kind == "foot":
            ank, toe = pts[f"{name[0]}_ankle"], pts[f"{name[0]}_toe"]
            heel = 0.35 * s["ankle_to_toe"]
            o = (ank[0] - heel, ank[1], toe[2])  # heel, at the height of the toe tip
            h = math.hypot(toe[0] - o[0], toe[2] - o[2])
            frames.append(_frame(o, (toe[0] - o[0], 0.0, toe[2] - o[2]), (0.0, 0.0, -1.0)))
        else:
            start, end = {"upper_arm": ("shoulder", "elbow"), "lower_arm": ("elbow", "wrist"),
                          "hand": ("wrist", None), "thigh": ("hip", "knee"), "calf": ("knee", "ankle")}[kind]
            o = pts[f"{name[0]}_{start}"]
            h = s["hand_length"] if end is None else math.dist(o, pts[f"{name[0]}_{end}"])
            frames.append(_frame(o, _NZ, _X))
        if name == "head":
            params.append((s["head_c"], s["head_a"], s["head_b"], 1.0))
        else:
            params.append((h, s[f"{kind}_a"], s[f"{kind}_b"], s[f"{kind}_m"]))
    return torch.tensor(frames, dtype=torch.float64), torch.tensor(params, dtype=torch.float64)


@dataclass(frozen=True)
class _Tree:
    """The shape-independent structure ``BodyModel`` compiles (lists over the 36 DOFs, in
    ``DOF_NAMES`` order): rest axis, the joint its axis passes through, kind, parent DOF (-1
    for the first), limits, depth; the last DOF of each part; ancestors (P x 36) bool."""
    axes: list
    at: list
    prismatic: list
    parent_dof: list
    lower: list
    upper: list
    depth: list
    part_dof: list
    ancestors: list


@functools.cache
def _tree() -> _Tree:
    axes, at, prismatic, parent_dof, lower, upper = [], [], [], [], [], []
    last_dof = {}
    for j in JOINTS:
        prev = last_dof[j.parent] if j.parent else -1
        for name, (kind, axis), lo, hi in j.dofs:
            axes.append(axis)
            at.append(j.at)
            prismatic.append(kind == "prismatic")
            parent_dof.append(prev)
            lower.append(lo)
            upper.append(hi)
            prev = DOF_INDEX[name]
        last_dof[j.name] = prev
    depth = []
    for p in parent_dof:
        depth.append(0 if p < 0 else depth[p] + 1)
    part_dof = [last_dof[next(j.name for j in JOINTS if j.part == p)] for p in PART_NAMES]
    ancestors = [[False] * NUM_DOFS for _ in PART_NAMES]
    for i, d in enumerate(part_dof):
        while d >= 0:
            ancestors[i][d] = True
            d = parent_dof[d]
    return _Tree(axes, at, prismatic, parent_dof, lower, upper, depth, part_dof, ancestors)


class BodyModel:
    """The articulated model: tree, twists, rest frames and shapes as tensors.

    Everything derived from the shape dictionary is compiled once into index tensors here
    (cf. pytorch_kinematics ``Chain.__init__``); ``torchtrack.body.kinematics`` does the math.
    """

    def __init__(self, shape: dict[str, float] | None = None, dtype=torch.float32, device="cpu"):
        self.shape = dict(default_shape() if shape is None else shape)
        self.dtype, self.device = dtype, torch.device(device)
        pts = _rest_joints(self.shape)
        tree = _tree()
        axes, prismatic, parent_dof, lower, upper = tree.axes, tree.prismatic, tree.parent_dof, tree.lower, tree.upper
        points = [pts[at] for at in tree.at]
        depth, part_dof, ancestors = tree.depth, tree.part_dof, torch.tensor(tree.ancestors)
        frames, params = _shape_frames(self.shape, pts)

        f = dict(dtype=dtype, device=self.device)
        self.axes = torch.tensor(axes, **f)                 # (36, 3) unit axes at rest
        self.axis_points = torch.tensor(points, **f)        # (36, 3) a rest point on each axis
        self.prismatic = torch.tensor(prismatic, device=self.device)   # (36,)
        self.parent_dof = torch.tensor(parent_dof, device=self.device)  # (36,) -1 for the first
        self.dof_depth = torch.tensor(depth, device=self.device)        # (36,)
        self.lower = torch.tensor(lower, **f)               # (36,) joint-angle limits
        self.upper = torch.tensor(upper, **f)
        self.part_dof = torch.tensor(part_dof, device=self.device)      # (P,) last DOF of each part
        self.ancestors = ancestors.to(self.device)          # (P, 36) DOF k moves part p
        self.rest_frames = frames.to(**f)                   # (P, 4, 4) shape frames M_p at rest
        self.part_params = params.to(**f)                   # (P, 4) (h, a, b, m) / head (c, a, b, 1)
        self.is_ellipsoid = torch.tensor([p in ELLIPSOID_PARTS for p in PART_NAMES], device=self.device)
        self.joint_part = torch.tensor([PART_INDEX[JOINT_PART[n]] for n in JOINT_NAMES], device=self.device)
        self.rest_joints = torch.tensor([pts[n] for n in JOINT_NAMES], **f)   # (17, 3)
        self.rest_points = pts                              # {name: (x, y, z)} joints, lumbar, clavicles
        self.levels = [torch.nonzero(self.dof_depth == d)[:, 0] for d in range(int(max(depth)) + 1)]
        self.dof_order = torch.cat(self.levels)                 # (36,) every DOF after its parent
        self.twists = torch.where(self.prismatic[:, None], prismatic_twist(self.axes),   # (36, 6) at rest
                                  revolute_twist(self.axes, self.axis_points))
        self.exp_terms = exp_terms(self.twists)             # (3, 36, 4, 4), see twists.exp_terms
        # parent DOF of each DOF into a list of the 36 motions followed by the identity (index 36)
        self.parent_slot = torch.where(self.parent_dof >= 0, self.parent_dof, NUM_DOFS)
        self.level_parents = [self.parent_slot[level] for level in self.levels]   # per level (n,)

    def to(self, dtype=None, device=None) -> "BodyModel":
        return BodyModel(self.shape, dtype or self.dtype, device or self.device)

    def rest_pose(self, batch: int = 1) -> torch.Tensor:
        """The zero pose with the pelvis at its standing height: (batch, 36)."""
        pose = torch.zeros(batch, NUM_DOFS, dtype=self.dtype, device=self.device)
        pose[:, DOF_INDEX["tz"]] = self.shape["pelvis_height"]
        return pose

    def clamp_to_limits(self, pose: torch.Tensor, dofs: list[int] | None = None) -> torch.Tensor:
        """pose: (B, 36) -> (B, 36) with every angle inside its limits; with ``dofs``, pose is
        (B, len(dofs)), values of those DOFs."""
        lower, upper = (self.lower, self.upper) if dofs is None else (self.lower[dofs], self.upper[dofs])
        return torch.maximum(torch.minimum(pose, upper), lower)
