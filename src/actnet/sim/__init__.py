"""Simulation: MuJoCo scene, actuation, controllers, the control loop, rollouts, metrics."""
