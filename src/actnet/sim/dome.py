"""The collider dome: boxes thrown at the follower from a hemisphere of spawn points.

As in the thesis, spawn points are Hammersley points on a hemisphere around the avatar. One
box at a time is placed at a spawn point (chosen at random) and launched toward a randomly
chosen follower bone; after its lifetime it is removed (parked far below the floor) and,
after an optional pause, the next one is thrown. Gravity does not act on the box unless the
scene has gravity; then the box is launched on the parabola that reaches the target. Boxes
collide with the follower only. Everything is drawn from ``seed``. The dome works on either
body: it reads bones through ``bone_pose`` and ``bone_body_id`` (the free body's
:class:`~actnet.sim.scene.Scene` and the :class:`~actnet.sim.jointed_body.JointedBody`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import transforms as tf
from ..rig import BONES, bone_indices
from .body import Body
from .scene import EXTERNAL_CONAFFINITY, EXTERNAL_CONTYPE

BOX_BODY = "dome/box"
_PARKED = np.array([0.0, 0.0, -100.0])


@dataclass(frozen=True)
class DomeOptions:
    """Collider dome settings (metres, kilograms, seconds).

    Attributes:
        radius: hemisphere radius around the avatar's Hips (centred on the floor below them).
        points: number of Hammersley spawn points.
        box_size: box edge length.
        box_mass: box mass.
        speed: launch speed toward the target bone, m/s.
        lifetime: seconds a box lives before it is removed.
        pause: seconds between one box's removal and the next launch.
        target_bones: the follower bones boxes are aimed at.
        seed: random seed.
    """

    radius: float = 1.5
    points: int = 64
    box_size: float = 0.15
    box_mass: float = 2.0
    speed: float = 4.0
    lifetime: float = 1.0
    pause: float = 0.0
    target_bones: tuple[str, ...] = field(default=BONES)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("radius", "box_size", "box_mass", "speed", "lifetime"):
            if not getattr(self, name) > 0:
                raise ValueError(f"dome {name} must be positive, got {getattr(self, name)}")
        if self.points < 1 or self.pause < 0:
            raise ValueError("dome points must be >= 1 and pause >= 0")
        bone_indices(list(self.target_bones))

    def xml(self) -> str:
        """MJCF of the box body (parked), to add to the scene's worldbody."""
        h = self.box_size / 2
        return (
            f'<body name="{BOX_BODY}" pos="{_PARKED[0]} {_PARKED[1]} {_PARKED[2]}"><freejoint name="{BOX_BODY}"/>'
            f'<geom name="{BOX_BODY}" type="box" size="{h:.9g} {h:.9g} {h:.9g}" mass="{self.box_mass:.9g}" '
            f'contype="{EXTERNAL_CONTYPE}" conaffinity="{EXTERNAL_CONAFFINITY}" rgba="0.5 0.5 0.5 1"/></body>'
        )


def hammersley_hemisphere(n: int) -> np.ndarray:
    """``n`` unit vectors ``(n, 3)`` on the upper hemisphere (z >= 0), area-uniform, from the
    2-D Hammersley set (i/n, radical inverse of i in base 2)."""
    i = np.arange(n)
    u = (i + 0.5) / n
    v = np.array([_radical_inverse_base2(k) for k in i])
    z = u  # uniform height on the hemisphere = uniform area
    r = np.sqrt(1.0 - z * z)
    phi = 2.0 * np.pi * v
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _radical_inverse_base2(k: int) -> float:
    result, f = 0.0, 0.5
    while k:
        result += f * (k & 1)
        k >>= 1
        f *= 0.5
    return result


class ColliderDome:
    """A per-step hook for :func:`actnet.sim.loop.run` (``hook(step, scene)``) and
    :func:`actnet.sim.jointed_loop.run_jointed` (``before_step``); the model must hold the box
    (``SceneOptions(extra_worldbody=options.xml())``, or ``build_jointed(rig,
    extra_worldbody=options.xml())``). Steps are control steps. Records the box pose of every
    step in :attr:`box_qpos` ``(T, 7)`` and each launch in :attr:`launches` (step, target bone)."""

    def __init__(self, options: DomeOptions = DomeOptions()) -> None:
        self.options = options
        self.directions = hammersley_hemisphere(options.points)
        self._targets = bone_indices(list(options.target_bones))

    def reset(self, num_steps: int, scene: Body) -> None:
        m = scene.model
        body = m.body(BOX_BODY).id
        joint = m.body_jntadr[body]
        self._qadr, self._vadr = int(m.jnt_qposadr[joint]), int(m.jnt_dofadr[joint])
        dt = getattr(scene, "control_dt", m.opt.timestep)  # the jointed body steps physics 4x per control step
        self._gravity = np.array(m.opt.gravity)
        self._life = max(1, int(round(self.options.lifetime / dt)))
        self._pause = int(round(self.options.pause / dt))
        self._rng = np.random.default_rng(self.options.seed)
        self._next_launch, self._remove_at = 0, -1
        self.box_qpos = np.tile(np.r_[_PARKED, 1.0, 0.0, 0.0, 0.0], (num_steps, 1))
        self.launches: list[tuple[int, str]] = []
        self._park(scene)

    def __call__(self, step: int, scene: Body) -> None:
        if step == self._remove_at:
            self._park(scene)
            self._next_launch = step + self._pause
        if step == self._next_launch:
            self._launch(step, scene)
            self._remove_at = step + self._life
        elif self._remove_at < step:  # parked: keep it there (under gravity it would fall)
            self._park(scene)
        self.box_qpos[step] = scene.data.qpos[self._qadr : self._qadr + 7]

    before_step = __call__

    def _launch(self, step: int, scene: Body) -> None:
        d, rng = scene.data, self._rng
        bone = int(rng.choice(self._targets))
        hips = scene.bone_pose(0)[0]
        start = np.array([hips[0], hips[1], 0.0]) + self.options.radius * self.directions[rng.integers(len(self.directions))]
        pos, quat = scene.bone_pose(bone)
        aim = pos + tf.quat_rotate(quat, scene.model.body_ipos[scene.bone_body_id(bone)])  # centre of mass
        # The launch velocity that reaches the aim in the time the straight path takes at
        # the set speed (with no gravity: that straight path).
        velocity = self.options.speed * tf.normalize(aim - start)
        if self._gravity.any():
            flight = np.linalg.norm(aim - start) / self.options.speed
            velocity = (aim - start) / flight - 0.5 * self._gravity * flight
        d.qpos[self._qadr : self._qadr + 3] = start
        d.qpos[self._qadr + 3 : self._qadr + 7] = tf.normalize(rng.normal(size=4))
        d.qvel[self._vadr : self._vadr + 6] = np.r_[velocity, np.zeros(3)]
        self.launches.append((step, BONES[bone]))

    def _park(self, scene: Body) -> None:
        d = scene.data
        d.qpos[self._qadr : self._qadr + 7] = np.r_[_PARKED, 1.0, 0.0, 0.0, 0.0]
        d.qvel[self._vadr : self._vadr + 6] = 0.0
