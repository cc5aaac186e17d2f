"""MuJoCo's sparse mass matrix read by the compiled kernels (actnet.sim.mass), against
MuJoCo's own product and dense matrix, on both bodies."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from actnet.motion.library import load_clip
from actnet.sim import kernels
from actnet.sim.dome import DomeOptions
from actnet.sim.jointed_body import build_jointed
from actnet.sim.mass import mass_matrix_function, mass_of, sparse_layout
from actnet.sim.scene import SceneOptions, build_scene


def _moving_state(model: mujoco.MjModel, data: mujoco.MjData, seed: int) -> None:
    """A random pose (unit quaternions) and velocity, its inertia computed."""
    rng = np.random.default_rng(seed)
    data.qpos[:] = rng.normal(size=model.nq)
    for j in range(model.njnt):
        a, t = model.jnt_qposadr[j], model.jnt_type[j]
        q = slice(a + 3, a + 7) if t == mujoco.mjtJoint.mjJNT_FREE else slice(a, a + 4) if t == mujoco.mjtJoint.mjJNT_BALL else None
        if q is not None:
            data.qpos[q] /= np.linalg.norm(data.qpos[q])
    data.qvel[:] = rng.normal(size=model.nv)
    mujoco.mj_forward(model, data)


@pytest.mark.parametrize("body", ["free", "free with a dome box", "jointed"])
def test_the_sparse_layout_gives_mujocos_matrix_and_product(body):
    clip = load_clip("walk")
    if body == "jointed":
        model = build_jointed(clip.rig).model
    else:
        extra = DomeOptions().xml() if "box" in body else ""
        model = build_scene(clip.rig, SceneOptions(extra_worldbody=extra)).model
    data = mujoco.MjData(model)
    _moving_state(model, data, seed=3)
    dense = np.zeros((model.nv, model.nv))
    mass_matrix_function()(model, data, dense)
    layout = sparse_layout(model)
    mass = mass_of(data)
    rebuilt = np.zeros_like(dense)
    for i in range(model.nv):
        for k in range(layout.rowadr[i], layout.rowadr[i] + layout.rownnz[i]):
            rebuilt[i, layout.colind[k]] = rebuilt[layout.colind[k], i] = mass[k]
    np.testing.assert_array_equal(rebuilt, dense)
    np.testing.assert_array_equal(mass[layout.diagonal], np.diag(dense))
    x = np.random.default_rng(4).normal(size=model.nv)
    ours, theirs = np.zeros(model.nv), np.zeros(model.nv)
    kernels.symmetric_multiply(mass, layout.rowadr, layout.rownnz, layout.colind, x, ours)
    mujoco.mj_mulM(model, data, theirs, x)
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12)
    n = 96 if body != "jointed" else model.nv  # the follower's rows alone (a box after them)
    first = sparse_layout(model, n)
    part = np.zeros(n)
    kernels.symmetric_multiply(mass, first.rowadr, first.rownnz, first.colind, x, part)
    np.testing.assert_allclose(part, theirs[:n], rtol=1e-12, atol=1e-12)
