"""Simulation: MuJoCo scene, actuation, controllers, the control loop, rollouts, metrics."""

#: :attr:`actnet.sim.scene.SceneOptions.servo_stiffness` by default (here, so the command
#: line can name it without importing MuJoCo).
DEFAULT_SERVO_STIFFNESS = 4.0
