"""Controllers above the bodies and the data layer: the jointed body's reference controllers
(inverse dynamics, stable PD). The free body's controllers are in :mod:`actnet.sim` today."""
