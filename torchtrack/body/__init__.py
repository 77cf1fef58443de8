"""The articulated body: model (parts, tree, DOF sets, limits, sizes), twists, kinematics."""
from .model import (BodyModel, DofSet, DOF_NAMES, DOF_INDEX, JOINT_NAMES, JOINT_INDEX, LIMB_JOINTS,
                    NUM_DOFS, PART_NAMES, PART_INDEX, default_shape)
from .kinematics import Kinematics, forward_kinematics, point_jacobian

__all__ = ["BodyModel", "DofSet", "DOF_NAMES", "DOF_INDEX", "JOINT_NAMES", "JOINT_INDEX", "LIMB_JOINTS",
           "NUM_DOFS", "PART_NAMES", "PART_INDEX", "default_shape", "Kinematics", "forward_kinematics",
           "point_jacobian"]
