"""Body dimensions as a small parameter vector (the paper's §7: "adapting limb dimensions").

A shape vector ``s`` (S,) holds the natural logarithms of scale factors that multiply groups
of entries of a base shape dictionary (``default_shape``): ``s = 0`` is the base body, ``s_i =
log 1.1`` makes that group 10 % larger. Lengths and girths of the left and right sides share
one factor; a factor may also divide a key (the thigh/calf split). The girths are fitted only
with a model that has arms (``search.init.fit_body`` fits all parts): without them the
torso's silhouette includes the arms, and the fitted girths come out too large. Girths that
are not fitted follow the height the legs imply, as when the model is sized from joints.
``BOUND`` keeps every factor within -25 % .. +33 % of the base, and the fit pulls each towards
0 with a Gaussian prior of the parameter's own width.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchtrack.body.model import GIRTH_KEYS, PART_INDEX, height_from_legs, standing_pelvis_height


@dataclass(frozen=True)
class ShapeParameter:
    """One factor: the shape keys it scales (key, exponent: -1 divides by the factor), the parts
    whose outline it changes and its prior width (a log-scale)."""
    name: str
    keys: tuple
    parts: tuple
    sigma: float
    length: bool = False   # a segment length (known when the model is sized from joints)


_LEGS = ("l_thigh", "r_thigh", "l_calf", "r_calf", "l_foot", "r_foot")
_ARMS = ("l_upper_arm", "r_upper_arm", "l_lower_arm", "r_lower_arm", "l_hand", "r_hand")
# The leg's length is well seen in silhouettes, where the knee sits along it much less (a
# straight leg shows no knee): the split between thigh and calf has its own, narrow prior.
# The arms' length against the legs' varies more between people than the legs' prior of 0.08
# allows for (a narrow prior stops short of a skeleton's arms when fitted from its true poses),
# and arms hanging bent tell little of their length: a wide prior.
SHAPE_PARAMETERS = (
    ShapeParameter("leg_length", (("thigh_length", 1), ("calf_length", 1)), _LEGS, 0.08, True),
    ShapeParameter("thigh_calf_ratio", (("thigh_length", 1), ("calf_length", -1)), _LEGS, 0.02, True),
    ShapeParameter("torso_length", (("torso_length", 1),), ("pelvis", "chest", "head") + _ARMS, 0.1, True),
    ShapeParameter("foot_length", (("ankle_to_toe", 1),), ("l_foot", "r_foot"), 0.1, True),
    ShapeParameter("hip_width", (("hip_half_width", 1),), _LEGS, 0.1, True),
    ShapeParameter("arm_length", (("upper_arm_length", 1), ("lower_arm_length", 1)), _ARMS, 0.2, True),
    ShapeParameter("head_size", (("head_a", 1), ("head_b", 1), ("head_c", 1)), ("head",), 0.1),
    ShapeParameter("torso_girth", (("torso_a", 1), ("torso_b", 1)), ("pelvis", "chest"), 0.15),
    ShapeParameter("thigh_girth", (("thigh_a", 1), ("thigh_b", 1)), ("l_thigh", "r_thigh"), 0.15),
    ShapeParameter("calf_girth", (("calf_a", 1), ("calf_b", 1)), ("l_calf", "r_calf"), 0.15),
    ShapeParameter("arm_girth", (("upper_arm_a", 1), ("upper_arm_b", 1), ("lower_arm_a", 1), ("lower_arm_b", 1)),
                   ("l_upper_arm", "r_upper_arm", "l_lower_arm", "r_lower_arm"), 0.15),
    # the forearms and hands of their own (``ARM_DETAIL``): the split of the arm's length between
    # upper arm and forearm (like the thigh/calf split, but people differ more there), the
    # forearm's girth against the upper arm's, the hand's girth (not its length: below)
    ShapeParameter("forearm_ratio", (("upper_arm_length", 1), ("lower_arm_length", -1)), _ARMS, 0.1, True),
    ShapeParameter("forearm_girth", (("lower_arm_a", 1), ("lower_arm_b", 1)), ("l_lower_arm", "r_lower_arm"), 0.15),
    ShapeParameter("hand_girth", (("hand_a", 1), ("hand_b", 1)), ("l_hand", "r_hand"), 0.15),
)
SHAPE_NAMES = [p.name for p in SHAPE_PARAMETERS]
#: The factors that give forearms and hands their own geometry: fitted only when asked for
#: (``parameters_for``); the body models (``body.model.MODELS``) that ask.
ARM_DETAIL = frozenset({"forearm_ratio", "forearm_girth", "hand_girth"})
ARM_DETAIL_MODELS = frozenset({"articulated"})
BOUND = math.log(1.33)
#: Not fitted, these follow the height the legs imply: the girths, and the dimensions that
#: silhouettes do not separate from a fitted one (the ankle's height above the sole from the
#: calf, the head's distance above the torso from the torso's length: the neck is not modelled
#: and a free torso grows into it; the hand's length from the forearm's: the two read as one
#: limb, and a fitted hand shrinks while the forearm grows, the wrist sliding down the arm;
#: the torso's top above the neck, whose rim is not tracked).
FOLLOW_HEIGHT = GIRTH_KEYS | {"ankle_height", "neck_to_head", "hand_length", "shoulder_half_width", "torso_top"}


def parameters_for(parts: list[int], girths: bool = False, arms: bool = False) -> list[int]:
    """Indices into ``SHAPE_PARAMETERS`` of the factors that change at least one of the parts
    (part indices): the segment lengths, and the girths too if asked for; those of
    ``ARM_DETAIL`` only with ``arms``."""
    names = {n for n, i in PART_INDEX.items() if i in set(parts)}
    return [i for i, p in enumerate(SHAPE_PARAMETERS) if set(p.parts) & names and (p.length or girths)
            and (arms or p.name not in ARM_DETAIL)]


def prior_sigma(indices: list[int]) -> torch.Tensor:
    """Prior widths (log-scale) of the chosen factors: (S,) float64."""
    return torch.tensor([SHAPE_PARAMETERS[i].sigma for i in indices], dtype=torch.float64)


def apply_shape(base: dict[str, float], s: torch.Tensor, indices: list[int]) -> dict[str, float]:
    """The base shape with factors ``exp(s)`` applied. s: (S,) log-scales of the factors
    ``indices`` -> a new shape dictionary. As when sizing from joints (``shape_from_joints``),
    the body's height follows the legs' length, and with it the girths that are not fitted
    and ``pelvis_height``."""
    shape = dict(base)
    for value, i in zip(s.tolist(), indices):
        for key, exponent in SHAPE_PARAMETERS[i].keys:
            shape[key] *= math.exp(exponent * max(-BOUND, min(BOUND, value)))
    height = height_from_legs(shape["thigh_length"], shape["calf_length"])
    fitted = {key for i in indices for key, _ in SHAPE_PARAMETERS[i].keys}
    for key in FOLLOW_HEIGHT - fitted:
        shape[key] = base[key] * height / base["height"]
    shape["height"] = height
    shape["pelvis_height"] = standing_pelvis_height(shape)
    return shape


def split_legs(shape: dict[str, float], factor: float) -> dict[str, float]:
    """The body with legs ``factor`` times as long and what lies between the hips and the head's
    centre (the torso and the head's height above it) shorter by as much, both in proportion:
    standing, its head's top where it was; girths, arms and feet unchanged; its height the one
    its legs imply (``height_from_legs``, as ``apply_shape`` has it). The silhouettes place the
    head and the knees well and the hips, inside the pelvis's outline, hardly (the shape fit
    stays near the split it starts from: ``search.init.fit_bodies`` starts it from several)."""
    out = dict(shape)
    legs = shape["thigh_length"] + shape["calf_length"]
    shrink = 1 - (factor - 1) * legs / (shape["torso_length"] + shape["neck_to_head"])
    out["thigh_length"], out["calf_length"] = factor * shape["thigh_length"], factor * shape["calf_length"]
    out["torso_length"], out["neck_to_head"] = shrink * shape["torso_length"], shrink * shape["neck_to_head"]
    out["height"] = height_from_legs(out["thigh_length"], out["calf_length"])
    out["pelvis_height"] = standing_pelvis_height(out)
    return out


def drop_shoulders(shape: dict[str, float], drop: float) -> dict[str, float]:
    """The body with its shoulder joints ``drop`` of its height below the neck joint (``shoulder_drop``),
    the rest unchanged: the arms hang from there, as long as they were."""
    return {**shape, "shoulder_drop": drop * shape["height"]}
