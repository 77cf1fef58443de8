"""Export the body model's kinematic tree as URDF, for pytorch-kinematics and other tools.

The URDF is how the model is cross-checked against an independent implementation
(``pytorch_kinematics.build_chain_from_urdf(to_urdf(model).encode())``, see
``tests/body/test_kinematics.py``) and how it can be loaded into robotics viewers, IK solvers or
simulators. Conventions are those of ``torchtrack.body.model``:

* The root link ``world`` carries the root joint as three prismatic joints ``tx ty tz`` along
  world x, y, z followed by three revolute joints ``rz ry rx`` (the model's product order),
  joined through massless dummy links.
* Every other DOF of ``JOINTS`` is one revolute URDF joint named as in ``DOF_NAMES``, with
  dummy links between the Euler DOFs of one joint. The link after the last DOF of a joint is
  named exactly as the part it moves (``PART_NAMES``), or as the joint where it moves none
  (the clavicles).
* At rest every joint frame is world-aligned and sits at the rest position of its joint, so
  a joint's ``origin`` is the difference of rest positions and its ``axis`` is the model's
  world axis. Hence, for a pose ``theta``, the URDF frame of part ``p`` equals
  ``forward_kinematics(model, theta).motions[:, p] @ translation(rest position of p's joint)``.
* Limits come from ``model.lower``/``model.upper``; infinite ones are written as ``±1e6``.

Links carry no geometry or inertia: the shapes are elliptic frusta that URDF cannot express.
"""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

from torchtrack.body.model import DOF_NAMES, JOINTS, BodyModel

ROOT_LINK = "world"
_BIG = 1e6


def _num(x: float) -> str:
    return repr(float(x) + 0.0)  # shortest round-trip text; + 0.0 turns -0.0 into 0.0


def _vec(v) -> str:
    return " ".join(_num(x) for x in v)


def _limit(x: float) -> float:
    return max(-_BIG, min(_BIG, float(x)))


def to_urdf(model: BodyModel, name: str = "torchtrack_body") -> str:
    """The model's kinematic tree as a URDF document (a string).

    One URDF joint per DOF, named as in ``DOF_NAMES`` (so a pose ``(B, 36)`` maps to joint
    values by name); part links are named as in ``PART_NAMES``; the root link is ``world``.
    """
    axes = model.axes.double().cpu().tolist()
    points = model.axis_points.double().cpu().tolist()
    prismatic = model.prismatic.cpu().tolist()
    parent = model.parent_dof.cpu().tolist()
    lower, upper = model.lower.double().cpu().tolist(), model.upper.double().cpu().tolist()

    child_link: dict[int, str] = {}
    for j in JOINTS:
        for i, (dof, *_rest) in enumerate(j.dofs):
            last = i == len(j.dofs) - 1
            child_link[DOF_NAMES.index(dof)] = (j.part or j.name) if last else f"{j.name}__{dof}"

    lines = ['<?xml version="1.0"?>', f"<robot name={quoteattr(name)}>", f"  <link name={quoteattr(ROOT_LINK)}/>"]
    for k, dof in enumerate(DOF_NAMES):
        p = parent[k]
        parent_link = ROOT_LINK if p < 0 else child_link[p]
        origin = points[k] if p < 0 else [a - b for a, b in zip(points[k], points[p])]
        kind = "prismatic" if prismatic[k] else "revolute"
        lines += [
            f"  <link name={quoteattr(child_link[k])}/>",
            f"  <joint name={quoteattr(dof)} type=\"{kind}\">",
            f"    <parent link={quoteattr(parent_link)}/>",
            f"    <child link={quoteattr(child_link[k])}/>",
            f"    <origin xyz=\"{_vec(origin)}\" rpy=\"0 0 0\"/>",
            f"    <axis xyz=\"{_vec(axes[k])}\"/>",
            f"    <limit lower=\"{_num(_limit(lower[k]))}\" upper=\"{_num(_limit(upper[k]))}\" "
            f"effort=\"1000\" velocity=\"100\"/>",
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
