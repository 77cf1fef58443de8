"""The feet's shadows: background subtraction keeps the shadow a foot casts on the floor as
foreground, a blob under and around each foot. Edges found below a foot are then the
shadow's, and fitting them pulls the feet down into it: the calves grow (body fit) or the
legs stretch (tracking). The samples of the lower legs near the floor whose outward image
normal points towards the floor's image are therefore not used: the feet's other sides still
place them, and a raised foot or a calf seen from below (a knee raise, a swinging shank)
keeps them all.

With two views the calves' lower ends are what keeps the legs apart where they cross, so
tracking drops them only from three views on (``TrackerConfig.shadows`` None); the body fit
always does. The measurements behind both choices: README, Accuracy.
"""
from __future__ import annotations

import torch

from torchtrack.body.model import PART_INDEX

#: Parts whose floor-facing samples are dropped: the feet and the calves (whose lower ends
#: stand in the foot's blob when the feet are not fitted).
SHADOW_PARTS = ("l_foot", "r_foot", "l_calf", "r_calf")
#: Only samples this close to the floor (metres, z = 0) can have found a shadow's edge: the
#: shadow lies on the floor, and a foot more than a few centimetres up casts none beside it.
FLOOR_REACH = 0.2


def floor_facing(height: torch.Tensor, down: torch.Tensor, lower: torch.Tensor) -> torch.Tensor:
    """Which samples of the lower legs are near the floor and face its image: their outward
    normal has a component along the image motion of their point moved towards the floor
    (``down`` > 0, so it holds for any camera roll or lens distortion) -- the shadow spreads
    around the foot, past the toes and the heel too.

    height: (B, V, N) the samples' world z;  down: (B, V, N) n^T d(uv)/d(-z), the normal's
    component along that motion;  lower: (N,) bool the samples of ``SHADOW_PARTS``
    (``shadowed``, once per template) -> (B, V, N) bool"""
    return (down > 0) & (height < FLOOR_REACH) & lower


def shadowed(parts: torch.Tensor) -> torch.Tensor:
    """Which samples belong to ``SHADOW_PARTS``: parts (N,) part index -> (N,) bool."""
    return torch.isin(parts, torch.tensor([PART_INDEX[p] for p in SHADOW_PARTS], device=parts.device))
