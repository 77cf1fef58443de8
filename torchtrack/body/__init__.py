"""The articulated body: model (parts, tree, DOF sets, limits, sizes), twists, kinematics."""
from torchtrack.body.kinematics import Kinematics, forward_kinematics, point_jacobian
from torchtrack.body.model import (DOF_INDEX, DOF_NAMES, JOINT_INDEX, JOINT_NAMES, LIMB_JOINTS, NUM_DOFS, PART_INDEX,
                                   PART_NAMES, BodyModel, DofSet, default_shape)

__all__ = ["BodyModel", "DofSet", "DOF_NAMES", "DOF_INDEX", "JOINT_NAMES", "JOINT_INDEX", "LIMB_JOINTS",
           "NUM_DOFS", "PART_NAMES", "PART_INDEX", "default_shape", "Kinematics", "forward_kinematics",
           "point_jacobian"]
