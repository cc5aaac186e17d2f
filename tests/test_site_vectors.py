"""Golden vectors for the closed loop in the page (web/src/sim/, checked by
web/test/sim.test.ts): the Python side computes, for observations of a real run, what the
browser's version must compute too: the analytic command and the free-joint velocity targets,
feature rows of three feature sets, the joint-gap correction, the extrapolated groundtruth of
the latency predictor and the per-step errors.

``tests/data/sim_vectors.json`` is committed; this test checks that it is what the Python code
computes now (so the page is tested against today's Python). Regenerate after a deliberate
change with ``.venv/bin/python tests/test_site_vectors.py``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from actnet.control.analytic import AnalyticController
from actnet.control.chain import chain_velocities
from actnet.control.compensated import extrapolate_pose
from actnet.data.features import FeatureSpec, compute_rows
from actnet.motion.library import load_clip, load_clips, prepare
from actnet.rig import PARENTS
from actnet.sim import kernels
from actnet.sim.loop import run

VECTORS = Path(__file__).resolve().parent / "data" / "sim_vectors.json"
#: Feature sets the page computes (the shipped bundle's is the first).
SPECS = {
    "rotvec": FeatureSpec(),
    "rotvec_heading_velocities": FeatureSpec(heading_frame=True, velocities=True),
    "rotvec_inflight2": FeatureSpec(inflight_steps=2),
}
_STEPS = (1, 17, 60)


def vectors() -> dict:
    """The vectors, from a walk run with latency and an initial offset (errors not zero)."""
    clip = prepare(load_clip("walk").first_seconds(1.5), 0.02)
    offset = np.random.default_rng(0).normal(0.0, 0.02, (16, 3))
    traj = run(clip, AnalyticController(0.6), latency_steps=1, initial_offset=offset)
    out = {"dt": traj.dt, "parents": list(PARENTS), "offsets": clip.rig.offsets.tolist(), "cases": []}
    for t in _STEPS:
        qpos, qvel, tp, tq = traj.qpos[t], traj.qvel[t], traj.target_pos[t], traj.target_quat[t]
        v, w = np.zeros((16, 3)), np.zeros((16, 3))
        kernels.analytic_command(qpos, tp, tq, 0.7, 1.0 / traj.dt, v, w)
        qvel_des, delta = np.zeros((16, 6)), np.zeros((16, 6))
        kernels.velocity_delta(qpos, qvel, v, w, qvel_des, delta)
        inflight = traj.commands[t - 2 : t][None] if t >= 2 else np.zeros((1, 2, 16, 6))
        rows = {name: compute_rows(spec, qpos[None], qvel[None], tp[None], tq[None], inflight=inflight if spec.inflight_steps else None)[0][0].astype(np.float32) for name, spec in SPECS.items()}
        ext_pos, ext_quat = extrapolate_pose(traj.target_pos[t - 1], traj.target_quat[t - 1], tp, tq, 2)
        pos_err, track_err, rot_err, gap = np.zeros((1, 16)), np.zeros((1, 16)), np.zeros((1, 16)), np.zeros((1, 15))
        kernels.tracking_errors(traj.qpos[t : t + 2], tp[None], tq[None], clip.rig.offsets, np.asarray(PARENTS), pos_err, track_err, rot_err, gap)
        out["cases"].append({
            "step": t, "qpos": qpos.tolist(), "qvel": qvel.tolist(), "target_pos": tp.tolist(), "target_quat": tq.tolist(),
            "prev_target_pos": traj.target_pos[t - 1].tolist(), "prev_target_quat": traj.target_quat[t - 1].tolist(),
            "analytic_gain": 0.7, "v": v.tolist(), "w": w.tolist(), "qvel_des": qvel_des.tolist(), "delta": delta.tolist(),
            "inflight": inflight[0].tolist(), "feature_rows": {k: r.astype(float).tolist() for k, r in rows.items()},
            "chain_1": chain_velocities(qpos[:, :3], qpos[:, 3:], tp, tq, v, w, traj.dt, 1.0).tolist(),
            "chain_half": chain_velocities(qpos[:, :3], qpos[:, 3:], tp, tq, v, w, traj.dt, 0.5).tolist(),
            "extrapolated_pos": ext_pos.tolist(), "extrapolated_quat": ext_quat.tolist(),
            "next_qpos": traj.qpos[t + 1].tolist(), "pos_err": pos_err[0].tolist(), "rot_err": rot_err[0].tolist(), "gap": gap[0].tolist(),
        })  # fmt: skip
    out["specs"] = {name: spec.to_dict() for name, spec in SPECS.items()}
    out["scene"] = _scene(load_clips(["02_01"])[0].rig)  # a bundled CMU clip: its own skeleton
    return out


def _scene(rig) -> dict:
    """A rig as a rollout carries it, and the scene Python builds for it (the page rebuilds it
    for a dropped rollout)."""
    from actnet.rig import Rig
    from actnet.view.site import scene_document, scene_settings

    scene = scene_document(Rig.from_dict(rig.to_dict()), 0.02)
    return {"rig": rig.to_dict(), "dt": 0.02, "mjcf": scene["mjcf"], "dof_damping": scene["dof_damping"], **scene_settings()}


def test_the_committed_vectors_are_what_python_computes_now():
    committed = json.loads(VECTORS.read_text())
    now = json.loads(json.dumps(vectors()))
    assert committed.keys() == now.keys()
    for a, b in zip(committed["cases"], now["cases"]):
        assert a.keys() == b.keys() and a["feature_rows"].keys() == b["feature_rows"].keys()
        pairs = [(k, a[k], b[k]) for k in a if k != "feature_rows"] + [(k, a["feature_rows"][k], b["feature_rows"][k]) for k in a["feature_rows"]]
        for key, x, y in pairs:
            np.testing.assert_allclose(np.asarray(x, dtype=float), np.asarray(y, dtype=float), rtol=0, atol=1e-12, err_msg=key)
    assert committed["specs"] == now["specs"]
    assert {k: v for k, v in committed["scene"].items() if k != "dof_damping"} == {k: v for k, v in now["scene"].items() if k != "dof_damping"}
    np.testing.assert_allclose(committed["scene"]["dof_damping"], now["scene"]["dof_damping"], rtol=1e-12)


if __name__ == "__main__":
    VECTORS.write_text(json.dumps(vectors(), separators=(",", ":")))
    print(f"wrote {VECTORS}", file=sys.stderr)
