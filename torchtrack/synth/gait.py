"""A built-in parametric normal walking gait for torchtrack's body model (treadmill style).

Sagittal joint angles over the gait cycle (0 % = heel strike of the same leg, 100 % = its
next heel strike), in degrees, tabulated every 5 % of the cycle and read off the normative
curves for adults walking at natural cadence in

* D. A. Winter, *The Biomechanics and Motor Control of Human Gait: Normal, Elderly and
  Pathological*, 2nd ed., University of Waterloo Press, 1991 (hip, knee, ankle), and
* J. Perry, J. M. Burnfield, *Gait Analysis: Normal and Pathological Function*, 2nd ed.,
  SLACK, 2010, ch. 4-7 (the same curves: hip 30 deg flexion at heel strike, 10 deg extension
  at 50 %; knee 15-20 deg loading response, 60 deg peak in swing at ~73 %; ankle 10 deg
  dorsiflexion in terminal stance, 15-20 deg plantarflexion just after toe-off at 62 %),
* M. P. Murray, S. B. Sepic, E. J. Barnard, "Patterns of sagittal rotation of the upper
  limbs in walking", *Physical Therapy* 47(4), 1967 (arm swing: the shoulder swings opposite
  to the ipsilateral hip, ~30 deg peak to peak at free speed, growing with speed; the elbow
  flexes 10-30 deg in phase with shoulder flexion).

The tables are smoothed into Fourier series (the first ``HARMONICS`` harmonics). The left leg
leads, the right leg is half a cycle behind; each arm swings with the opposite leg. Speed
scales the excursions (hip and arm swing grow with speed, the knee's swing peak a little)
and, unless given, the cadence (steps per minute). The pelvis stays at x = 0 (treadmill), sways
2 cm towards the stance leg, rotates +-2 deg about z, and its height keeps the lowest point of
the feet on the floor, which gives the vertical bob of walking (a few cm, lowest in double
support). Conventions: ``torchtrack.body.model`` (subject faces +x, flexion positive).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, NUM_DOFS, PART_INDEX, BodyModel
from torchtrack.fit.contour import frustum_surface

HARMONICS = 6

# Degrees at 0, 5, ..., 95 % of the gait cycle (the curve is periodic: 100 % = 0 %).
HIP_FLEXION = [27, 26, 24, 20, 16, 11, 6, 2, -3, -7, -10, -9, -4, 4, 13, 21, 27, 30, 31, 29]
KNEE_FLEXION = [4, 12, 17, 19, 17, 13, 9, 6, 5, 6, 10, 18, 32, 46, 58, 62, 57, 44, 26, 10]
ANKLE_DORSIFLEXION = [0, -5, -4, 0, 3, 5, 7, 8, 10, 10, 7, 0, -12, -18, -12, -5, 0, 2, 2, 1]
#: Arm swing (Murray et al. 1967) as mean + amplitude * cos(2 pi (phase - peak)), degrees.
SHOULDER_FLEXION = (-6.0, 13.0, 0.52)
ELBOW_FLEXION = (20.0, 8.0, 0.55)
#: Frontal-plane hip: adduction in stance (peak ~20 %), abduction in swing, degrees.
HIP_ABDUCTION = (-1.0, 4.5, 0.70)

REFERENCE_SPEED = 1.3   # m/s of the tabulated curves (free walking)


@dataclass(frozen=True)
class GaitParams:
    """speed in m/s, cadence in steps per minute (None: from the speed); crouch: degrees of
    knee flexion added over the whole cycle (``crouch_offsets``)."""
    speed: float = 1.3
    cadence: float | None = None
    crouch: float = 0.0

    @property
    def steps_per_minute(self) -> float:
        # free-walking cadence grows about linearly with speed (~96 at 1.0 m/s, ~118 at 1.5)
        return self.cadence if self.cadence is not None else 52.0 + 44.0 * self.speed

    @property
    def stride_time(self) -> float:
        """Seconds per gait cycle (two steps)."""
        return 120.0 / self.steps_per_minute


PRESETS = {
    "slow": GaitParams(speed=1.0, cadence=96.0),
    "normal": GaitParams(speed=1.3, cadence=108.0),
    "fast": GaitParams(speed=1.5, cadence=118.0),
    "crouch": GaitParams(speed=0.9, cadence=100.0, crouch=30.0),
}


def crouch_offsets(crouch: float) -> dict[str, float]:
    """Degrees added to the normal curves by a crouch gait of ``crouch`` degrees of extra knee
    flexion (the pathological gait of, e.g., cerebral palsy: knees bent 30-40 deg or more
    through stance, hips flexed, ankles dorsiflexed, the trunk leaning forwards; Sutherland &
    Davids, *Clin. Orthop.* 288, 1993; Rodda et al., *J Bone Joint Surg* 86-B, 2004). The
    bent knee tilts the shank back, so the thigh tilts forwards by half of it and the ankle
    dorsiflexes by half of it to keep the foot under the body; the trunk leans by 0.4 of it,
    and the hips flex by as much again to keep the thighs where they were (``ry`` tilts the
    whole body). Keys: knee_flex, hip_flex, ankle_flex, lean (the root's ``ry``)."""
    lean = 0.4 * crouch
    return {"knee_flex": crouch, "hip_flex": 0.5 * crouch + lean, "ankle_flex": 0.5 * crouch, "lean": lean}


def _fourier(table) -> tuple[np.ndarray, np.ndarray, float]:
    y = np.asarray(table, dtype=np.float64)
    c = np.fft.rfft(y) / len(y)
    return c.real[1:HARMONICS + 1] * 2, -c.imag[1:HARMONICS + 1] * 2, float(c.real[0])


def _series(coef, phase: np.ndarray) -> np.ndarray:
    a, b, mean = coef
    k = np.arange(1, len(a) + 1)
    arg = 2 * math.pi * np.asarray(phase, dtype=np.float64)[..., None] * k
    return mean + (a * np.cos(arg) + b * np.sin(arg)).sum(-1)


_HIP, _KNEE, _ANKLE = _fourier(HIP_FLEXION), _fourier(KNEE_FLEXION), _fourier(ANKLE_DORSIFLEXION)


def _cosine(spec, phase):
    mean, amp, peak = spec
    return mean + amp * np.cos(2 * math.pi * (np.asarray(phase) - peak))


def gait_angles(phase, speed: float = REFERENCE_SPEED) -> dict[str, np.ndarray]:
    """Joint angles in degrees of one side at gait phase(s) in [0, 1) (0 = its heel strike).

    Keys: hip_flex, hip_abd, knee_flex, ankle_flex (dorsiflexion), shoulder_flex (of the arm
    on the *other* side, which swings with this leg), elbow_flex (same arm)."""
    phase = np.mod(np.asarray(phase, dtype=np.float64), 1.0)
    r = max(speed, 0.2) / REFERENCE_SPEED
    hip = _series(_HIP, phase)
    hip = _HIP[2] + (hip - _HIP[2]) * r ** 0.35
    knee = _series(_KNEE, phase) * r ** 0.15
    ankle = _series(_ANKLE, phase)
    # the arm opposite this leg swings forward with it: shoulder peak flexion at this leg's ~0 %
    sh_mean, sh_amp, sh_peak = SHOULDER_FLEXION
    shoulder = _cosine((sh_mean, sh_amp * r, sh_peak - 0.5), phase)
    el_mean, el_amp, el_peak = ELBOW_FLEXION
    elbow = _cosine((el_mean, el_amp * r, el_peak - 0.5), phase)
    return {"hip_flex": hip, "hip_abd": _cosine(HIP_ABDUCTION, phase), "knee_flex": knee,
            "ankle_flex": ankle, "shoulder_flex": shoulder, "elbow_flex": elbow}


def _sole_points(model: BodyModel) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on the surface of each foot frustum in its shape frame: (2, M, 3) and part indices."""
    parts = [PART_INDEX["l_foot"], PART_INDEX["r_foot"]]
    s = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None]
    phi = torch.linspace(0, 2 * math.pi, 17, dtype=torch.float64)[:-1]
    pts = [frustum_surface(*model.part_params[p].double(), s, phi).reshape(-1, 3) for p in parts]
    return torch.stack(pts), torch.tensor(parts)


def foot_heights(model: BodyModel, poses: torch.Tensor) -> torch.Tensor:
    """Height of the lowest surface point of each foot: poses (F, 36) -> (F, 2) metres (l, r)."""
    kin = forward_kinematics(model, poses)
    local, parts = _sole_points(model)
    fr = kin.frames[:, parts].to(torch.float64)                                  # (F, 2, 4, 4)
    world = (fr[:, :, None, :3, :3] @ local[None, :, :, :, None])[..., 0] + fr[:, :, None, :3, 3]
    return world[..., 2].min(-1).values


def gait_poses(frames: int, fps: float = 30.0, preset: str | None = "slow", speed: float | None = None,
               cadence: float | None = None, model: BodyModel | None = None, phase0: float = 0.0,
               dtype=torch.float32) -> torch.Tensor:
    """Full poses of a treadmill walk: (frames, 36) in ``DOF_NAMES`` order.

    ``preset`` ('slow' ~1.0 m/s, 'normal' ~1.3, 'fast' ~1.5; 'crouch' 0.9 m/s with the knees
    30 deg more bent, ``crouch_offsets``) gives speed, cadence and crouch; ``speed``
    and ``cadence`` override it. ``phase0`` is the left leg's gait phase at frame 0 (0 = left
    heel strike). The pelvis height is set per frame so that the lowest point of the feet of
    ``model`` (default: the default body) touches the floor z = 0; the subject faces +x."""
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown gait preset {preset!r} (expected one of {', '.join(PRESETS)})")
    base = PRESETS[preset] if preset is not None else GaitParams()
    params = GaitParams(speed if speed is not None else base.speed,
                        cadence if cadence is not None else (base.cadence if speed is None else None), base.crouch)
    crouch = crouch_offsets(params.crouch)
    if frames < 1 or fps <= 0:
        raise ValueError(f"frames must be >= 1 and fps > 0 (got {frames}, {fps})")
    model = model or BodyModel(dtype=torch.float64)
    t = np.arange(frames) / fps
    phase_l = phase0 + t / params.stride_time
    pose = np.zeros((frames, NUM_DOFS))
    deg = math.radians
    for side, ph in (("l", phase_l), ("r", phase_l + 0.5)):
        a = gait_angles(ph, params.speed)
        arm = "r" if side == "l" else "l"
        pose[:, DOF_INDEX[f"{side}_hip_flex"]] = np.radians(a["hip_flex"] + crouch["hip_flex"])
        pose[:, DOF_INDEX[f"{side}_hip_abd"]] = np.radians(a["hip_abd"])
        pose[:, DOF_INDEX[f"{side}_knee_flex"]] = np.radians(a["knee_flex"] + crouch["knee_flex"])
        pose[:, DOF_INDEX[f"{side}_ankle_flex"]] = np.radians(a["ankle_flex"] + crouch["ankle_flex"])
        pose[:, DOF_INDEX[f"{arm}_shoulder_flex"]] = np.radians(a["shoulder_flex"])
        pose[:, DOF_INDEX[f"{arm}_elbow_flex"]] = np.radians(a["elbow_flex"])
        pose[:, DOF_INDEX[f"{arm}_shoulder_abd"]] = deg(6.0)     # arms hang clear of the torso
    cyc = 2 * math.pi * phase_l
    pose[:, DOF_INDEX["ty"]] = 0.02 * np.cos(cyc - 2 * math.pi * 0.25)     # over the stance leg
    pose[:, DOF_INDEX["rz"]] = -deg(2.0) * np.cos(cyc)                      # leading hip forward
    pose[:, DOF_INDEX["ry"]] = deg(2.0 + crouch["lean"])                    # slight forward lean
    pose[:, DOF_INDEX["neck_flex"]] = -deg(2.0)                             # head upright
    pose[:, DOF_INDEX["tz"]] = model.shape["pelvis_height"]
    p = torch.tensor(pose, dtype=torch.float64)
    m64 = model if model.dtype == torch.float64 else model.to(dtype=torch.float64)
    low = foot_heights(m64, p).min(-1).values
    p[:, DOF_INDEX["tz"]] -= low
    return p.to(dtype)
