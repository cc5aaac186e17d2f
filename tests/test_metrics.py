"""Closed-loop metrics: contact hits and their recovery."""

import numpy as np
import pytest


def test_hit_recoveries():
    from actnet.sim.metrics import hit_recoveries

    contact = np.zeros(20, bool)
    contact[2:4] = True  # hit 1: steps 2-3
    contact[10] = True  # hit 2: step 10
    contact[18:] = True  # hit 3: runs to the end
    err = np.zeros((20, 16))
    err[2:7, 5] = 0.03  # hit 1: back below 1 cm at step 7, 4 steps after its last contact step 3
    err[10:18, 0] = 0.02  # hit 2: not back before hit 3 starts
    err[18:, 0] = 0.02
    assert hit_recoveries(contact, err, 0.02) == [pytest.approx(0.08), None, None]
    assert hit_recoveries(np.zeros(5, bool), np.zeros((5, 16)), 0.02) == []
