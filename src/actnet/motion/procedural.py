"""Built-in procedural motion clips: deterministic, smooth, human-range motions on the rig.

Every clip is written as parent-relative (local) joint angles that are smooth functions of time
(sums of sinusoids, C2 bumps, and keyframes blended with quintic smoothstep), composed down the
hierarchy to world rotations: ``q_world[b] = q_world[parent] * q_local[b]`` (the root's local
rotation is its world rotation). Local angles are anatomical, in the parent's canonical frame
(rest pose = T-pose facing +x, left = +y, z up):

* trunk (Hips as root, Spine, Chest, Head): ``flex`` bends forward (about +y), ``lat`` bends to
  the body's left, ``twist`` turns to the left (about +z); ``R = Rz(twist) Ry(flex) Rx(-lat)``.
* shoulder: ``down`` lowers the arm from horizontal in the frontal plane (about 78 degrees hangs
  it at the side, negative raises it), then ``flex`` swings it forward about the lateral axis;
  ``twist`` turns the humerus about its own axis, positive inward (internal rotation; about
  -90 degrees with the arm raised and the elbow bent points the forearm up):
  ``R = Ry(-flex) Rx(-down) Ry(twist)``.
* elbow ``Rz(-elbow)`` and wrist ``Rz(-wrist) Rx(wrist_dev)``: flexion in [0, 150] degrees
  bends the forearm forward when the arm hangs.
* hip ``Ry(-flex) Rx(abd) Rz(ext)`` (thigh forward, sideways out, toes out); knee ``Ry(knee)``
  with ``knee`` in [0, 140] degrees (the shank only folds backward); ankle
  ``Ry(plantar) Rx(roll)``, by default on top of the angles that keep the sole level.

Angles are authored for the left side; the right side uses the mirror image of the same
semantics (``(w, x, y, z) -> (w, -x, y, -z)``), so equal left and right values give a
left/right symmetric pose.

The root is placed from the pose: its height keeps the lowest foot point (ankle or toe, by a
smooth soft-minimum) at its rest-pose height, so the feet stay on the floor (z = 0 at the
rig's rest sole) unless a clip adds a hop (``lift``, metres); horizontally it keeps the
supporting foot (the lower one, by smooth weights, or a clip's prescribed ``support`` share)
where it stands in the neutral standing pose, so the feet barely slide and the root stays
within a few centimetres of the origin (a squat moves the hips back about 0.1 m). Every clip
starts and ends in the same pose with matching velocities, so all of them loop
(``meta["period"]`` is the cycle of cyclic clips).

Angles in the authoring tables below are degrees (converted once); everything the module
returns is in radians, metres and seconds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .. import transforms as tf
from ..rig import BONE_INDEX, MIRROR_POLAR, MIRROR_QUAT, NUM_BONES, Rig, mirror_bones, world_rotations
from .clip import MotionClip

__all__ = ["BUILTIN_CLIPS", "builtin_clip"]

#: Temperature (metres) of the soft-minimum over foot points that sets the root height: the
#: supporting foot sits at most ``tau * ln 4`` (about 5 mm) below its rest height.
_GROUND_TAU = 0.004
#: Temperature (metres) of the soft-max weights that pick the supporting foot horizontally.
_SUPPORT_TAU = 0.03

# Neutral standing pose (degrees): arms hanging at the sides, elbows and knees slightly bent.
_NEUTRAL: dict[str, float] = {
    "root_yaw": 0.0, "root_pitch": 1.0, "root_roll": 0.0, "lift": 0.0, "support": np.nan,
    "spine_flex": 0.0, "spine_lat": 0.0, "spine_twist": 0.0,
    "chest_flex": 0.0, "chest_lat": 0.0, "chest_twist": 0.0,
    "head_flex": 0.0, "head_lat": 0.0, "head_twist": 0.0,
    **{f"{s}_{k}": v for s in "lr" for k, v in (
        ("arm_down", 78.0), ("arm_flex", 4.0), ("arm_twist", 0.0),
        ("elbow", 12.0), ("wrist", 5.0), ("wrist_dev", 0.0),
        ("hip_flex", 3.0), ("hip_abd", 1.0), ("hip_ext", 4.0), ("knee", 4.0),
        ("ankle", 0.0), ("ankle_roll", 0.0), ("foot_flat", 1.0),
    )},
}  # fmt: skip


# ---------------------------------------------------------------------------- smooth shapes
def _smootherstep(x: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 ramp on [0, 1] with zero first and second derivatives at both ends."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _bump(phase: np.ndarray) -> np.ndarray:
    """``max(0, sin(2 pi phase))^3``: a C2 lift in the first half of each cycle, 0 in the second."""
    return np.maximum(0.0, np.sin(2.0 * np.pi * phase)) ** 3


def _wave(t: np.ndarray, period: float, phase: float = 0.0) -> np.ndarray:
    """``sin(2 pi (t / period + phase))``."""
    return np.sin(2.0 * np.pi * (t / period + phase))


def _keyframes(t: np.ndarray, keys: list[tuple[float, dict[str, float]]]) -> dict[str, np.ndarray]:
    """Parameters (degrees) from keyframes ``(time s, overrides of the neutral pose)``.

    Consecutive keys are blended with :func:`_smootherstep`, so the motion is C2 and rests
    (zero velocity) at each key. Time wraps at the last key, whose pose must equal the first,
    so the clip loops.
    """
    times = np.array([k[0] for k in keys], dtype=np.float64)
    if times[0] != 0.0 or np.any(np.diff(times) <= 0):
        raise ValueError("keyframe times must start at 0 and increase")
    names = set().union(*(k[1] for k in keys))
    table = {n: np.array([k[1].get(n, _NEUTRAL[n]) for k in keys]) for n in names}
    for n, v in table.items():
        if v[0] != v[-1]:
            raise ValueError(f"keyframed parameter {n!r} does not loop")
    tm = np.mod(t, times[-1])
    seg = np.clip(np.searchsorted(times, tm, side="right") - 1, 0, len(times) - 2)
    s = _smootherstep((tm - times[seg]) / (times[seg + 1] - times[seg]))
    return {n: v[seg] + s * (v[seg + 1] - v[seg]) for n, v in table.items()}


def _params(t: np.ndarray, **overrides: np.ndarray | float) -> dict[str, np.ndarray]:
    """The neutral pose over time ``t`` with some parameters replaced (degrees; lift metres)."""
    out = {n: np.full(t.shape, v) for n, v in _NEUTRAL.items()}
    for n, v in overrides.items():
        if n not in _NEUTRAL:
            raise KeyError(f"unknown pose parameter {n!r}")
        out[n] = np.broadcast_to(np.asarray(v, dtype=np.float64), t.shape).copy()
    return out


# ---------------------------------------------------------------------------- the clips
def _idle(t: np.ndarray) -> dict[str, np.ndarray]:
    """Quiet standing: breathing every 4 s, a slow 8 s weight sway, a glance around."""
    b = _wave(t, 4.0)  # breath: + = inhale
    s = _wave(t, 8.0)  # sway: + = hips to the left
    g = _wave(t, 8.0, 0.15)
    return _params(
        t,
        root_pitch=1.0 + 0.4 * b,
        spine_flex=-0.8 * b, chest_flex=-1.2 * b, chest_lat=-1.0 * s,
        head_flex=1.5 * b + 2.0 * _wave(t, 8.0, 0.4), head_twist=10.0 * g, head_lat=1.5 * s,
        l_arm_down=78.0 - 1.5 * b + 1.5 * s, r_arm_down=78.0 - 1.5 * b - 1.5 * s,
        l_arm_flex=4.0 + 2.0 * g, r_arm_flex=4.0 - 2.0 * g,
        l_elbow=12.0 + 3.0 * _wave(t, 8.0, 0.3), r_elbow=12.0 + 3.0 * _wave(t, 8.0, 0.8),
        # Both legs lean the same way, so with the feet planted the hips shift sideways.
        l_hip_abd=1.0 - 2.0 * s, r_hip_abd=1.0 + 2.0 * s,
        l_knee=4.0 + 2.0 * (1.0 - s), r_knee=4.0 + 2.0 * (1.0 + s),
        l_hip_flex=3.4 + 1.0 * (1.0 - s) + 0.4 * b, r_hip_flex=3.4 + 1.0 * (1.0 + s) + 0.4 * b,
    )  # fmt: skip


def _walk(t: np.ndarray, period: float = 1.0) -> dict[str, np.ndarray]:
    """Walking in place (marching): each leg lifts in turn, arms swing in counter-phase."""
    ph = t / period
    lift_l, lift_r = _bump(ph), _bump(ph - 0.5)
    s = np.sin(2.0 * np.pi * ph)  # + while the left leg is up
    return _params(
        t,
        root_yaw=-4.0 * s, root_roll=2.5 * (lift_l - lift_r), root_pitch=2.0,
        spine_lat=-3.5 * (lift_l - lift_r), spine_twist=3.0 * s, chest_twist=4.0 * s,
        head_twist=-3.0 * s, head_lat=1.0 * (lift_l - lift_r),
        l_arm_flex=5.0 - 22.0 * s, r_arm_flex=5.0 + 22.0 * s,
        l_elbow=22.0 - 10.0 * s, r_elbow=22.0 + 10.0 * s,
        l_arm_down=80.0 + 2.0 * s, r_arm_down=80.0 - 2.0 * s,
        l_hip_flex=4.5 + 40.0 * lift_l, r_hip_flex=4.5 + 40.0 * lift_r,
        l_knee=5.0 + 68.0 * lift_l, r_knee=5.0 + 68.0 * lift_r,
        l_ankle=12.0 * lift_l, r_ankle=12.0 * lift_r,
        # The stance hip adducts under the dropping pelvis, shifting the weight over that foot.
        l_hip_abd=1.0 + 5.0 * lift_l - 5.5 * lift_r, r_hip_abd=1.0 + 5.0 * lift_r - 5.5 * lift_l,
        l_hip_ext=4.0 - 4.0 * lift_l, r_hip_ext=4.0 - 4.0 * lift_r,
        support=0.5 - 0.5 * s,
    )  # fmt: skip


def _run(t: np.ndarray, period: float = 0.7) -> dict[str, np.ndarray]:
    """Running in place: high knees, bent pumping arms, a short flight between steps."""
    ph = t / period
    lift_l, lift_r = _bump(ph), _bump(ph - 0.5)
    s = np.sin(2.0 * np.pi * ph)
    flight = (0.5 + 0.5 * np.cos(4.0 * np.pi * ph)) ** 2  # 1 when the feet swap, 0 mid-stance
    return _params(
        t,
        lift=0.035 * flight,
        root_pitch=6.0, root_yaw=-5.0 * s, root_roll=2.0 * (lift_l - lift_r),
        spine_flex=2.0, chest_flex=2.0, spine_twist=3.0 * s, chest_twist=5.0 * s,
        spine_lat=-2.0 * (lift_l - lift_r), head_flex=-6.0, head_twist=-3.0 * s,
        l_arm_down=80.0, r_arm_down=80.0,
        l_arm_flex=15.0 - 38.0 * s, r_arm_flex=15.0 + 38.0 * s,
        l_elbow=85.0 - 12.0 * s, r_elbow=85.0 + 12.0 * s,
        l_wrist=10.0, r_wrist=10.0,
        l_hip_flex=10.0 + 55.0 * lift_l + 7.0 * lift_r, r_hip_flex=10.0 + 55.0 * lift_r + 7.0 * lift_l,
        l_knee=8.0 + 92.0 * lift_l + 14.0 * lift_r, r_knee=8.0 + 92.0 * lift_r + 14.0 * lift_l,
        l_ankle=25.0 * lift_l + 15.0 * flight, r_ankle=25.0 * lift_r + 15.0 * flight,
        l_hip_abd=1.0 + 4.5 * lift_l - 5.0 * lift_r, r_hip_abd=1.0 + 4.5 * lift_r - 5.0 * lift_l,
        l_hip_ext=4.0 - 4.0 * lift_l, r_hip_ext=4.0 - 4.0 * lift_r,
        support=0.5 - 0.5 * s,
    )  # fmt: skip


_REACH_OUT = {
    "root_pitch": 5.0, "spine_flex": 10.0, "spine_lat": 5.0, "spine_twist": -8.0,
    "chest_flex": 8.0, "chest_lat": 3.0, "chest_twist": -10.0,
    "head_flex": 12.0, "head_twist": 40.0, "head_lat": 3.0,
    "l_arm_down": 40.0, "l_arm_flex": 95.0, "l_arm_twist": 10.0, "l_elbow": 8.0, "l_wrist": -20.0,
    "r_arm_down": 80.0, "r_arm_flex": -8.0, "r_elbow": 16.0,
    "l_knee": 12.0, "l_hip_flex": 11.0, "r_knee": 7.0, "r_hip_flex": 8.5,
}  # fmt: skip


def _reach_left(t: np.ndarray) -> dict[str, np.ndarray]:
    """Reach forward-left at shoulder height, grab, bring the hand to the chest, return."""
    grab = {**_REACH_OUT, "l_wrist": 25.0, "l_elbow": 14.0, "l_arm_twist": 5.0}
    held = {
        "root_pitch": 2.0, "spine_flex": 2.0, "chest_flex": 2.0, "chest_twist": -4.0,
        "head_flex": 20.0, "head_twist": 12.0,
        "l_arm_down": 70.0, "l_arm_flex": 45.0, "l_arm_twist": 15.0, "l_elbow": 110.0, "l_wrist": 20.0,
        "r_elbow": 14.0,
    }  # fmt: skip
    keys = [(0.0, {}), (0.4, {}), (1.6, _REACH_OUT), (1.9, _REACH_OUT), (2.3, grab), (2.6, grab),
            (3.7, held), (4.4, held), (5.6, {}), (6.0, {})]  # fmt: skip
    return _params(t, **_keyframes(t, keys))


def _squat(t: np.ndarray, period: float = 2.5) -> dict[str, np.ndarray]:
    """Bodyweight squats: hips back and down, knees forward, arms raised forward for balance."""
    d = _keyframes(t, [(0.0, {"lift": 0.0}), (0.25, {}), (1.1, {"lift": 1.0}), (1.4, {"lift": 1.0}),
                       (2.25, {}), (period, {})])["lift"]  # fmt: skip
    return _params(
        t,
        root_pitch=1.0 + 27.0 * d, spine_flex=4.0 * d, chest_flex=4.0 * d, head_flex=-27.0 * d,
        l_arm_down=78.0 + 10.0 * d, r_arm_down=78.0 + 10.0 * d,
        l_arm_flex=4.0 + 118.0 * d, r_arm_flex=4.0 + 118.0 * d,
        l_elbow=12.0 - 6.0 * d, r_elbow=12.0 - 6.0 * d,
        l_hip_flex=3.0 + 95.0 * d, r_hip_flex=3.0 + 95.0 * d,
        l_hip_abd=1.0 + 4.0 * d, r_hip_abd=1.0 + 4.0 * d,
        l_knee=4.0 + 98.0 * d, r_knee=4.0 + 98.0 * d,
    )  # fmt: skip


def _jumping_jacks(t: np.ndarray, period: float = 1.2) -> dict[str, np.ndarray]:
    """Jumping jacks: hop the feet apart while the arms sweep overhead, hop back."""
    ph = t / period
    o = 0.5 - 0.5 * np.cos(2.0 * np.pi * ph)  # 0 closed, 1 open
    c = np.cos(2.0 * np.pi * ph) ** 2  # landings (closed and open): knees absorb
    air = np.sin(2.0 * np.pi * ph) ** 4  # mid-transition: in the air
    arms = {"arm_down": 78.0 - 156.0 * o, "arm_flex": 4.0 + 6.0 * o, "elbow": 12.0 + 6.0 * o, "wrist": 5.0}
    legs = {"hip_abd": 1.0 + 17.0 * o, "hip_ext": 4.0 + 8.0 * o, "hip_flex": 3.0 + 17.0 * c,
            "knee": 4.0 + 22.0 * c, "ankle": 18.0 * air}  # fmt: skip
    sides = {f"{s}_{k}": v for s in "lr" for k, v in {**arms, **legs}.items()}
    return _params(t, lift=0.07 * air, root_pitch=2.0 + 6.0 * c, head_flex=-3.0 * c, **sides)


def _dance(t: np.ndarray, bar: float = 2.0) -> dict[str, np.ndarray]:
    """A groove at 120 beats/min: side-to-side weight shifts with step-touches, hip sway,
    counter-twisting torso, alternating raised arms pumping on the beat, head nods."""
    s = _wave(t, bar)  # weight side: + = left
    beat = 0.5 - 0.5 * np.cos(2.0 * np.pi * 4.0 * t / bar)  # 1 on each beat (every 0.5 s)
    up_l = 0.5 + 0.5 * s  # the left arm is up while the weight is on the left
    tap_l, tap_r = _bump(t / bar + 0.5), _bump(t / bar)  # the unweighted foot taps
    return _params(
        t,
        root_yaw=12.0 * s, root_roll=-6.0 * s, root_pitch=4.0 + 3.0 * beat,
        spine_twist=-10.0 * s, chest_twist=-14.0 * s + 6.0 * _wave(t, bar / 2.0),
        spine_lat=5.0 * s, chest_lat=4.0 * s, chest_flex=-2.0 * beat,
        head_flex=8.0 * beat - 4.0, head_twist=10.0 * s, head_lat=-4.0 * s,
        l_arm_down=60.0 - 100.0 * up_l, r_arm_down=60.0 - 100.0 * (1.0 - up_l),
        l_arm_flex=25.0 + 15.0 * s, r_arm_flex=25.0 - 15.0 * s,
        l_arm_twist=-30.0 * up_l, r_arm_twist=-30.0 * (1.0 - up_l),
        l_elbow=50.0 + 35.0 * beat, r_elbow=50.0 + 35.0 * beat,
        l_wrist=10.0 + 15.0 * beat, r_wrist=10.0 + 15.0 * beat,
        # Feet planted under the weight, the legs lean into the shift and bounce on the beat.
        l_hip_abd=4.0 - 6.0 * s + 10.0 * tap_l, r_hip_abd=4.0 + 6.0 * s + 10.0 * tap_r,
        l_hip_ext=8.0 + 6.0 * s, r_hip_ext=8.0 - 6.0 * s,
        l_hip_flex=10.0 + 12.0 * beat + 15.0 * tap_l, r_hip_flex=10.0 + 12.0 * beat + 15.0 * tap_r,
        l_knee=12.0 + 18.0 * beat + 30.0 * tap_l, r_knee=12.0 + 18.0 * beat + 30.0 * tap_r,
        l_ankle=15.0 * tap_l, r_ankle=15.0 * tap_r,
        support=0.5 + 0.5 * s,
    )  # fmt: skip


def _wave_hand(t: np.ndarray) -> dict[str, np.ndarray]:
    """Raise the right hand above the head, wave it side to side at 1.5 Hz, lower it."""
    up = {"r_arm_down": -40.0, "r_arm_flex": 15.0, "r_arm_twist": -80.0, "r_elbow": 50.0, "r_wrist": 0.0,
          "chest_lat": 3.0, "spine_lat": 2.0, "head_twist": -12.0, "head_flex": -8.0, "head_lat": -4.0,
          "l_arm_down": 80.0}  # fmt: skip
    p = _keyframes(t, [(0.0, {}), (0.3, {}), (1.3, up), (4.6, up), (5.6, {}), (6.0, {})])
    env = _keyframes(t, [(0.0, {"lift": 0.0}), (1.1, {}), (1.7, {"lift": 1.0}),
                         (4.2, {"lift": 1.0}), (4.8, {}), (6.0, {})])["lift"]  # fmt: skip
    w = env * _wave(t - 1.1, 1.0 / 1.5)
    p["r_elbow"] = p["r_elbow"] + 28.0 * w
    p["r_wrist"] = p["r_wrist"] + 18.0 * env * _wave(t - 1.1, 1.0 / 1.5, -0.08)
    p["chest_lat"] = p["chest_lat"] + 1.0 * w
    return _params(t, **p)


def _kick(t: np.ndarray) -> dict[str, np.ndarray]:
    """A right front kick from a guard: chamber the knee, snap the leg out, re-chamber, step down."""
    guard = {"l_arm_down": 72.0, "l_arm_flex": 55.0, "l_elbow": 115.0, "l_arm_twist": 40.0,
             "r_arm_down": 72.0, "r_arm_flex": 55.0, "r_elbow": 115.0, "r_arm_twist": 40.0,
             "l_knee": 12.0, "l_hip_flex": 9.0, "r_knee": 12.0, "r_hip_flex": 9.0,
             "head_flex": 3.0, "root_pitch": 3.0}  # fmt: skip
    chamber = {**guard, "r_hip_flex": 75.0, "r_knee": 110.0, "r_ankle": 20.0, "r_foot_flat": 0.0,
               "root_pitch": -4.0, "l_knee": 18.0, "l_hip_flex": 5.0, "spine_flex": -3.0,
               "head_flex": 8.0}  # fmt: skip
    out = {**chamber, "r_hip_flex": 82.0, "r_knee": 8.0, "r_ankle": 25.0, "root_pitch": -10.0,
           "l_hip_flex": -1.0, "spine_flex": -4.0, "head_flex": 14.0, "l_arm_flex": 40.0, "r_arm_flex": 30.0,
           "r_elbow": 95.0}  # fmt: skip
    keys = [(0.0, {}), (0.3, {}), (0.9, guard), (1.3, chamber), (1.65, out), (1.8, out),
            (2.15, chamber), (2.6, guard), (3.1, {}), (3.4, {})]  # fmt: skip
    return _params(t, **_keyframes(t, keys))


def _punch(t: np.ndarray) -> dict[str, np.ndarray]:
    """A boxing jab (left) and cross (right) from a guard, twice, turning the torso into the cross."""
    guard = {"l_arm_down": 72.0, "l_arm_flex": 55.0, "l_elbow": 118.0, "l_arm_twist": 40.0,
             "r_arm_down": 72.0, "r_arm_flex": 50.0, "r_elbow": 120.0, "r_arm_twist": 40.0,
             "l_knee": 14.0, "r_knee": 14.0, "l_hip_flex": 12.0, "r_hip_flex": 12.0,
             "root_pitch": 5.0, "head_flex": 6.0, "spine_twist": -4.0, "chest_twist": -4.0}  # fmt: skip
    jab = {**guard, "l_arm_down": 82.0, "l_arm_flex": 90.0, "l_elbow": 8.0, "l_arm_twist": -5.0,
           "spine_twist": -10.0, "chest_twist": -10.0, "head_twist": 18.0}  # fmt: skip
    cross = {**guard, "r_arm_down": 84.0, "r_arm_flex": 100.0, "r_elbow": 8.0, "r_arm_twist": -5.0,
             "spine_twist": 12.0, "chest_twist": 14.0, "head_twist": -22.0, "root_yaw": 8.0,
             "r_hip_ext": -6.0, "l_knee": 18.0, "l_hip_flex": 14.0}  # fmt: skip
    keys = [(0.0, {}), (0.3, {}), (0.9, guard), (1.15, jab), (1.25, jab), (1.55, guard),
            (1.85, cross), (1.95, cross), (2.3, guard), (2.55, jab), (2.65, jab), (2.95, guard),
            (3.25, cross), (3.35, cross), (3.7, guard), (4.4, {}), (4.6, {})]  # fmt: skip
    return _params(t, **_keyframes(t, keys))


def _look_around(t: np.ndarray) -> dict[str, np.ndarray]:
    """Look left, right, up and down, turning the head and (less) the chest."""
    left = {"head_twist": 55.0, "chest_twist": 12.0, "spine_twist": 6.0, "head_flex": 3.0,
            "root_yaw": 4.0, "r_arm_flex": 8.0, "l_arm_flex": 0.0}  # fmt: skip
    right = {"head_twist": -55.0, "chest_twist": -12.0, "spine_twist": -6.0, "head_flex": 3.0,
             "root_yaw": -4.0, "r_arm_flex": 0.0, "l_arm_flex": 8.0}  # fmt: skip
    up = {"head_flex": -35.0, "chest_flex": -6.0, "spine_flex": -3.0}
    down = {"head_flex": 38.0, "chest_flex": 6.0, "spine_flex": 3.0}
    keys = [(0.0, {}), (0.5, {}), (1.6, left), (2.4, left), (3.9, right), (4.7, right), (5.6, {}),
            (6.4, up), (7.0, up), (8.0, down), (8.6, down), (9.6, {}), (10.0, {})]  # fmt: skip
    return _params(t, **_keyframes(t, keys))


# name -> (generator, default seconds, cycle period in seconds or None, description)
_SPECS: dict[str, tuple[Callable[[np.ndarray], dict[str, np.ndarray]], float, float | None, str]] = {
    "idle": (_idle, 8.0, 8.0, "standing: breathing, slight weight sway, glancing around (8 s cycle)"),
    "walk": (_walk, 6.0, 1.0, "walking in place: alternating knee lifts, counter-swinging arms (1 s stride)"),
    "run": (_run, 5.6, 0.7, "running in place: high knees, pumping bent arms, short flights (0.7 s stride)"),
    "reach_left": (_reach_left, 6.0, None, "reach forward-left with the left hand, grab, bring it to the chest, return"),
    "reach_right": (_reach_left, 6.0, None, "reach forward-right with the right hand, grab, bring it to the chest, return"),
    "squat": (_squat, 7.5, 2.5, "three bodyweight squats, arms raised forward (2.5 s each)"),
    "jumping_jacks": (_jumping_jacks, 6.0, 1.2, "five jumping jacks with small hops (1.2 s each)"),
    "dance": (_dance, 8.0, 2.0, "120 bpm groove: weight shifts, hip sway, torso twist, arm pumps (2 s bar)"),
    "wave": (_wave_hand, 6.0, None, "raise the right hand above the head and wave it at 1.5 Hz"),
    "kick": (_kick, 3.4, None, "a right front kick from a boxing guard"),
    "punch": (_punch, 4.6, None, "jab-cross combination twice from a boxing guard"),
    "look_around": (_look_around, 10.0, None, "look left, right, up and down"),
}  # fmt: skip

#: Built-in clip names -> one-line descriptions.
BUILTIN_CLIPS: dict[str, str] = {name: spec[3] for name, spec in _SPECS.items()}

#: The clips produced as the mirror image of another (name -> source name).
_MIRRORED = {"reach_right": "reach_left"}


def builtin_clip(name: str, *, rig: Rig | None = None, fps: float = 50.0, seconds: float | None = None) -> MotionClip:
    """A built-in procedural clip (see :data:`BUILTIN_CLIPS`).

    Args:
        name: clip name.
        rig: the body (default :meth:`Rig.default`); the root is placed for its proportions.
        fps: frames per second; frame ``i`` is the pose at ``i / fps`` seconds.
        seconds: duration (default: the clip's natural length, whole cycles for cyclic clips,
            so frame ``T`` would equal frame 0). Longer durations repeat the motion.

    Returns:
        A :class:`MotionClip` with ``round(seconds * fps)`` frames (at least one);
        ``meta`` holds ``procedural`` (True), ``default_seconds``, ``period`` (the cycle of
        cyclic clips, seconds, else None) and ``loop_seconds`` (after which it repeats).
    """
    if name not in _SPECS:
        raise ValueError(f"unknown built-in clip {name!r}; available: {', '.join(sorted(_SPECS))}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    gen, default_seconds, period, _ = _SPECS[name]
    if seconds is None:
        seconds = default_seconds
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be positive, got {seconds}")
    rig = rig if rig is not None else Rig.default()
    n = max(1, round(seconds * fps))
    t = np.arange(n) / float(fps)
    root, rot = _build(gen(t), rig)
    if name in _MIRRORED:
        root, rot = root * MIRROR_POLAR, mirror_bones(rot, MIRROR_QUAT)
    meta = {"procedural": True, "default_seconds": default_seconds, "period": period, "loop_seconds": default_seconds}
    return MotionClip(name=name, fps=fps, root_positions=root, rotations=rot, rig=rig, meta=meta)


# ---------------------------------------------------------------------------- pose -> clip
def _mirror_q(q: np.ndarray) -> np.ndarray:
    """The mirror image (y -> -y) of rotations ``(..., 4)``: ``(w, x, y, z) -> (w, -x, y, -z)``."""
    return q * MIRROR_QUAT


def _q(axis: str, deg: np.ndarray) -> np.ndarray:
    return tf.axis_angle_quat(axis, np.deg2rad(deg))


def _chain(*qs: np.ndarray) -> np.ndarray:
    out = qs[0]
    for q in qs[1:]:
        out = tf.quat_mul(out, q)
    return out


def _trunk(p: dict[str, np.ndarray], prefix: str) -> np.ndarray:
    return _chain(_q("Z", p[f"{prefix}_twist"]), _q("Y", p[f"{prefix}_flex"]), _q("X", -p[f"{prefix}_lat"]))


def _local_rotations(p: dict[str, np.ndarray]) -> np.ndarray:
    """Parent-relative rotations ``(T, 16, 4)`` (the root's in the world) from parameters."""
    T = p["root_yaw"].shape[0]
    local = tf.quat_identity((T, NUM_BONES))
    root = _chain(_q("Z", p["root_yaw"]), _q("Y", p["root_pitch"]), _q("X", -p["root_roll"]))
    local[:, 0] = root
    local[:, BONE_INDEX["Spine"]] = _trunk(p, "spine")
    local[:, BONE_INDEX["Chest"]] = _trunk(p, "chest")
    local[:, BONE_INDEX["Head"]] = _trunk(p, "head")
    for s, side in (("l", "Left"), ("r", "Right")):
        m = (lambda q: q) if s == "l" else _mirror_q
        # Seen from this side, the root's roll and the mirror flip: the right side sees -roll.
        roll = p["root_roll"] if s == "l" else -p["root_roll"]
        arm = _chain(_q("Y", -p[f"{s}_arm_flex"]), _q("X", -p[f"{s}_arm_down"]), _q("Y", p[f"{s}_arm_twist"]))
        local[:, BONE_INDEX[f"{side}Arm"]] = m(arm)
        local[:, BONE_INDEX[f"{side}ForeArm"]] = m(_q("Z", -p[f"{s}_elbow"]))
        local[:, BONE_INDEX[f"{side}Hand"]] = m(_chain(_q("Z", -p[f"{s}_wrist"]), _q("X", p[f"{s}_wrist_dev"])))
        hip = _chain(_q("Y", -p[f"{s}_hip_flex"]), _q("X", p[f"{s}_hip_abd"]), _q("Z", p[f"{s}_hip_ext"]))
        local[:, BONE_INDEX[f"{side}UpLeg"]] = m(hip)
        local[:, BONE_INDEX[f"{side}Leg"]] = m(_q("Y", p[f"{s}_knee"]))
        # With foot_flat = 1 the ankle keeps the sole level (small-angle compensation of the
        # chain's pitch and roll) and ankle / ankle_roll add to that; with 0 they are the
        # ankle's own angles (a foot in the air, e.g. kicking).
        flat = p[f"{s}_foot_flat"]
        pitch = flat * (p[f"{s}_hip_flex"] - p[f"{s}_knee"] - p["root_pitch"]) + p[f"{s}_ankle"]
        ankle_roll = flat * (roll - p[f"{s}_hip_abd"]) + p[f"{s}_ankle_roll"]
        local[:, BONE_INDEX[f"{side}Foot"]] = m(_chain(_q("Y", pitch), _q("X", ankle_roll)))
    return local


def _foot_points(rig: Rig, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Ankle and toe of each foot ``(T, 2, 2, 3)`` metres: [left, right] x [ankle, toe]."""
    feet = [BONE_INDEX["LeftFoot"], BONE_INDEX["RightFoot"]]
    ankle = pos[:, feet]
    toe = ankle + tf.quat_rotate(rot[:, feet], rig.segment_ends[feet])
    return np.stack([ankle, toe], axis=2)


def _softmin(x: np.ndarray, tau: float, axis: int) -> np.ndarray:
    """``-tau log mean exp(-x / tau)``: smooth, between ``min`` and ``min + tau ln n``."""
    lo = np.min(x, axis=axis, keepdims=True)
    return np.squeeze(lo, axis) - tau * np.log(np.mean(np.exp(-(x - lo) / tau), axis=axis))


def _build(p: dict[str, np.ndarray], rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Root positions ``(T, 3)`` m and world rotations ``(T, 16, 4)`` of a parameter set."""
    rot = world_rotations(_local_rotations(p))
    T = rot.shape[0]
    rest_root = np.asarray(rig.offsets[0], dtype=np.float64)
    # Foot points with the root at its rest position: heights are compared with the T-pose's
    # (feet on the floor), horizontal positions with the neutral standing pose's.
    ident = tf.quat_identity((1, NUM_BONES))
    rest = _foot_points(rig, rig.forward_kinematics(rest_root[None], ident), ident)
    neutral_rot = world_rotations(_local_rotations(_params(np.zeros(1))))
    neutral = _foot_points(rig, rig.forward_kinematics(rest_root[None], neutral_rot), neutral_rot)
    pts = _foot_points(rig, rig.forward_kinematics(np.broadcast_to(rest_root, (T, 3)), rot), rot)
    clearance = pts[..., 2] - rest[..., 2]  # (T, 2 feet, 2 points), metres above rest height
    ground = _softmin(clearance.reshape(T, 4), _GROUND_TAU, axis=1)
    per_foot = _softmin(clearance, _GROUND_TAU, axis=2)  # (T, 2)
    w = np.exp(-(per_foot - per_foot.min(axis=1, keepdims=True)) / _SUPPORT_TAU)
    w /= w.sum(axis=1, keepdims=True)
    given = np.isfinite(p["support"])  # a clip may prescribe the left foot's share instead
    w[given] = np.stack([p["support"][given], 1.0 - p["support"][given]], axis=-1)
    # Keep the (weighted) supporting foot's centre where it stands in the neutral pose.
    centre = pts.mean(axis=2)[..., :2]  # (T, 2 feet, xy)
    slide = np.sum(w[..., None] * (neutral.mean(axis=2)[..., :2] - centre), axis=1)
    root = np.empty((T, 3))
    root[:, :2] = rest_root[:2] + slide
    root[:, 2] = rest_root[2] - ground + p["lift"]
    return root, rot
