"""Recording datasets from real simulation runs."""

import numpy as np
import pytest

from actnet.data.features import FeatureSpec, mirror_features, mirror_labels
from actnet.data.recorder import RecordingError, RecordOptions, record, target_moves, validate_rows
from actnet.data.store import load_dataset, read_metadata, save_dataset
from actnet.motion.library import load_clip, prepare
from actnet.sim.dome import ColliderDome, DomeOptions, hammersley_hemisphere
from actnet.sim.perturb import PerturbOptions

from conftest import static_clip, synthetic_clip


@pytest.fixture(scope="module")
def clips():
    return [prepare(load_clip("walk"), seconds=2.0), prepare(load_clip("wave"), seconds=2.0)]


def test_rows_are_the_analytic_commands_and_errors(clips):
    ds = record(clips, RecordOptions(spec=FeatureSpec("rotvec"), mirror=False))
    assert len(ds) == sum(c.num_frames - 1 for c in clips)
    assert [r["clip"] for r in ds.runs] == ["walk", "wave"]
    # rotvec features and gain-1 labels: y = X / dt, exactly what the controller closes.
    assert np.allclose(ds.y, ds.X / 0.02, rtol=1e-4, atol=1e-5)
    # Perfect tracking: the error at step t is the motion of the clip from frame t to t+1.
    walk = clips[0]
    motion = walk.positions[1:] - walk.positions[:-1]
    assert np.allclose(ds.X[: walk.num_frames - 1, 0:3], motion[:, 0], atol=1e-6)
    assert not ds.contact.any()
    assert (ds.step[: walk.num_frames - 1] == np.arange(walk.num_frames - 1)).all()


def test_mirrored_rows_are_the_mirror_image_of_plain_rows(clips):
    for spec in (FeatureSpec("rotvec"), FeatureSpec("thesis"), FeatureSpec("rotvec", heading_frame=True, velocities=True)):
        ds = record(clips[:1], RecordOptions(spec=spec))
        b = ds.boundaries
        plain, mirrored = slice(b[0], b[1]), slice(b[1], b[2])
        assert ds.runs[1]["mirrored"] and ds.runs[1]["clip"] == "walk"
        tol = 1e-3 if spec.name == "thesis" else 1e-5
        assert np.allclose(mirror_features(spec, ds.X[plain]), ds.X[mirrored], atol=tol)
        assert np.allclose(mirror_labels(spec, ds.y[plain]), ds.y[mirrored], atol=tol * 50)


def test_dome_boxes_hit_the_follower_and_perturbations_leave_perfect_tracking(clips):
    base = record(clips[:1], RecordOptions(mirror=False))
    hit = record(clips[:1], RecordOptions(mirror=False, dome=DomeOptions(speed=6.0, lifetime=0.5)))
    assert hit.contact.any()
    pushed = record(clips[:1], RecordOptions(mirror=False, perturb=PerturbOptions(rate=10.0)))
    # Labels stay the analytic command for the state visited, even off the perfect path.
    assert np.allclose(pushed.y, pushed.X / 0.02, rtol=1e-4, atol=1e-5)
    deviation = np.abs(pushed.X - base.X).max()
    assert deviation > 1e-3
    # Seeded: the same options give the same bytes.
    again = record(clips[:1], RecordOptions(mirror=False, perturb=PerturbOptions(rate=10.0)))
    assert np.array_equal(again.X, pushed.X)
    other = record(clips[:1], RecordOptions(mirror=False, perturb=PerturbOptions(rate=10.0), seed=1))
    assert not np.array_equal(other.X, pushed.X)


def test_parallel_workers_give_the_same_dataset(clips):
    opts = RecordOptions(dome=DomeOptions(), perturb=PerturbOptions())
    a = record(clips, opts, workers=1)
    b = record(clips, opts, workers=2)
    assert np.array_equal(a.X, b.X) and np.array_equal(a.y, b.y) and a.runs == b.runs


def test_bone_subset_sizes_everything(clips):
    spec = FeatureSpec("thesis", bones=("Hips", "LeftUpLeg"))
    ds = record(clips[:1], RecordOptions(spec=spec, mirror=False))
    assert ds.X.shape[1] == 12 and ds.y.shape[1] == 12


def test_store_round_trip_and_metadata(tmp_path, clips):
    ds = record(clips, RecordOptions(spec=FeatureSpec("thesis", velocities=True), dome=DomeOptions(), seed=7))
    path = save_dataset(ds, tmp_path / "d.parquet")
    back = load_dataset(path)
    assert np.array_equal(back.X, ds.X) and np.array_equal(back.y, ds.y)
    assert back.X.dtype == np.float32 and back.runs == ds.runs and back.spec == ds.spec
    assert np.array_equal(back.contact, ds.contact) and np.array_equal(back.step, ds.step)
    meta = read_metadata(path)
    assert meta["features"]["name"] == "thesis" and meta["features"]["version"] == 1
    assert meta["dt"] == 0.02 and meta["seed"] == 7 and meta["recorder"]["dome"]["radius"] == 1.5
    assert meta["bones"][0] == "Hips" and "actnet_version" in meta
    assert [r["duration_s"] for r in meta["runs"]][:1] == [pytest.approx((clips[0].num_frames - 1) * 0.02)]
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    assert table.column_names[:7] == ["clip", "mirrored", "step", "time", "contact", "Hips.err_pos.x", "Hips.err_pos.y"]
    assert "Hips.vel.x" in table.column_names and "Hips.cur_angvel.z" in table.column_names
    assert str(table.schema.field("Hips.err_pos.x").type) == "float"


def test_bad_dataset_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "none.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(ValueError, match="not a Parquet file"):
        load_dataset(tmp_path / "junk.parquet")
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"a": [1]}), tmp_path / "plain.parquet")
    with pytest.raises(ValueError, match="not an actnet dataset"):
        load_dataset(tmp_path / "plain.parquet")


def test_validation_names_run_and_step():
    X = np.ones((5, 6))
    X[3, 2] = np.nan
    with pytest.raises(RecordingError, match="walk: step 3: non-finite features"):
        validate_rows("walk", X, np.ones((5, 6)))
    X = np.ones((5, 6))
    X[2] = 0
    with pytest.raises(RecordingError, match="walk: step 2: all-zero feature row"):
        validate_rows("walk", X, np.ones((5, 6)))
    # A still groundtruth legitimately gives zero rows.
    validate_rows("still", X, np.ones((5, 6)), moving=np.array([True, True, False, True, True]))


def test_a_still_clip_records_zero_rows_without_error():
    ds = record([static_clip(1.0)], RecordOptions(mirror=False))
    assert not ds.X.any()


def test_target_moves_detects_motion():
    from actnet.control.analytic import AnalyticController
    from actnet.sim.loop import run

    traj = run(synthetic_clip(1.0), AnalyticController())
    assert target_moves(traj)[1:].all()


def test_hammersley_points_cover_the_hemisphere():
    p = hammersley_hemisphere(64)
    assert np.allclose(np.linalg.norm(p, axis=1), 1)
    assert (p[:, 2] >= 0).all()
    assert abs(p[:, 0].mean()) < 0.05 and abs(p[:, 1].mean()) < 0.05 and abs(p[:, 2].mean() - 0.5) < 0.02
    with pytest.raises(ValueError, match="radius"):
        DomeOptions(radius=0)
    with pytest.raises(ValueError, match="unknown bone"):
        DomeOptions(target_bones=("Tail",))


def test_dome_launches_from_the_hemisphere_toward_target_bones():
    from actnet.control.analytic import AnalyticController
    from actnet.sim.loop import run
    from actnet.sim.scene import SceneOptions

    opts = DomeOptions(lifetime=0.4, target_bones=("Head",), seed=3)
    dome = ColliderDome(opts)
    clip = prepare(load_clip("idle"), seconds=4.0)
    traj = run(clip, AnalyticController(), options=SceneOptions(extra_worldbody=opts.xml()), hooks=[dome])
    assert len(dome.launches) == 10 and {b for _, b in dome.launches} == {"Head"}
    steps = [s for s, _ in dome.launches]
    centres = traj.qpos[steps, 0, :3] * [1, 1, 0]  # floor below the follower's Hips
    assert np.allclose(np.linalg.norm(dome.box_qpos[steps, :3] - centres, axis=1), opts.radius, atol=1e-9)
    assert traj.contact.sum() > 0


@pytest.mark.parametrize("extras", [{}, {"dome": DomeOptions(), "perturb": PerturbOptions()}], ids=["plain", "dome+perturb"])
def test_records_every_real_mocap_clip(mocap_files, tmp_path, extras):
    from actnet.motion.retarget import load_bvh

    clips = [prepare(load_bvh(p)) for p in mocap_files]
    ds = record(clips, RecordOptions(spec=FeatureSpec("thesis"), **extras))
    assert len(ds.runs) == 2 * len(mocap_files)
    assert np.isfinite(ds.X).all() and np.isfinite(ds.y).all()
    if extras:
        assert ds.contact.sum() > 100
    back = load_dataset(save_dataset(ds, tmp_path / "all.parquet"))
    assert np.array_equal(back.X, ds.X) and back.runs == ds.runs
