"""The thesis's CSV layout: Parquet → CSV → Parquet round trips, inference without runs.json,
errors that name file, line and column."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from actnet.data.csv_io import export_csv, import_csv
from actnet.data.features import FeatureSpec
from actnet.data.store import Dataset, load_dataset, save_dataset

SUBSET = FeatureSpec("thesis", bones=("Hips", "LeftUpLeg"))


def make_dataset(spec=SUBSET, clips=(("walk", 30), ("run", 25), ("jump", 12)), seed=0, dt=0.02) -> Dataset:
    """Random rows, several runs (each clip plain, then mirrored), some contact rows."""
    runs = [{"clip": c, "mirrored": m, "rows": n, "duration_s": n * dt, "seed": seed} for c, n in clips for m in (False, True)]
    n = sum(r["rows"] for r in runs)
    rng = np.random.default_rng(seed)
    step = np.concatenate([np.arange(r["rows"]) for r in runs]).astype(np.int32)
    X = (rng.standard_normal((n, spec.num_features)) * 10.0 ** rng.integers(-8, 4, (n, spec.num_features))).astype(np.float32)
    return Dataset(
        spec=spec, X=X, y=rng.standard_normal((n, spec.num_labels)).astype(np.float32), runs=runs, step=step,
        time=(step * dt).astype(np.float32), contact=rng.random(n) < 0.1, meta={"dt": dt, "seed": seed},
    )  # fmt: skip


def assert_same(a: Dataset, b: Dataset, runs=True) -> None:
    assert a.spec == b.spec
    assert a.X.dtype == b.X.dtype == np.float32
    assert np.array_equal(a.X.view(np.int32), b.X.view(np.int32))  # bit for bit, -0.0 included
    assert np.array_equal(a.y.view(np.int32), b.y.view(np.int32))
    assert np.array_equal(a.step, b.step) and b.step.dtype == np.int32
    if runs:
        assert a.runs == b.runs
        assert np.array_equal(a.time, b.time) and np.array_equal(a.contact, b.contact)


@pytest.mark.parametrize(
    "spec", [SUBSET, FeatureSpec("rotvec"), FeatureSpec("rotvec", velocities=True, heading_frame=True, bones=("Spine", "Head", "RightFoot"))]
)
def test_parquet_csv_parquet_round_trip(tmp_path: Path, spec: FeatureSpec):
    ds = make_dataset(spec)
    ds.X[0, 0] = -0.0
    pq1 = save_dataset(ds, tmp_path / "a.parquet")
    loaded = load_dataset(pq1)
    x_path, y_path = export_csv(loaded, tmp_path / "csv")
    assert (x_path.name, y_path.name) == ("X.csv", "y.csv") and (tmp_path / "csv" / "runs.json").is_file()
    assert x_path.read_text().splitlines()[0] == ",".join(["step", *spec.feature_columns()])
    back = import_csv(x_path, y_path)
    assert_same(loaded, back)
    assert back.meta == loaded.meta
    again = load_dataset(save_dataset(back, tmp_path / "b.parquet"))
    assert_same(loaded, again)
    assert again.meta == loaded.meta
    assert not list((tmp_path / "csv").glob("*.tmp"))  # atomic writes leave no temporaries


def test_time_not_step_dt_is_kept(tmp_path: Path):
    ds = make_dataset()
    ds.time = ds.time + np.float32(0.5)
    back = import_csv(*export_csv(ds, tmp_path))
    assert np.array_equal(back.time, ds.time)


def test_without_runs_json_infers_runs_and_spec(tmp_path: Path):
    ds = make_dataset(FeatureSpec("thesis", velocities=True, bones=("Hips", "Head", "LeftUpLeg")))
    x_path, y_path = export_csv(ds, tmp_path)
    (tmp_path / "runs.json").unlink()
    back = import_csv(x_path, y_path, dt=0.01)
    assert_same(ds, back, runs=False)
    assert back.spec == FeatureSpec("thesis", velocities=True, bones=("Hips", "Head", "LeftUpLeg"))
    assert [r["rows"] for r in back.runs] == [r["rows"] for r in ds.runs]
    assert [r["clip"] for r in back.runs] == [f"run{i:03d}" for i in range(len(ds.runs))]
    assert np.array_equal(back.boundaries, ds.boundaries)
    assert np.allclose(back.time, ds.step * 0.01) and not back.contact.any()
    assert back.dt == 0.01
    assert import_csv(x_path, y_path, features="rotvec").spec.name == "rotvec"


def test_foreign_files_by_column_count(tmp_path: Path):
    """The thesis's own files: foreign header names (or none); 96 or 192 feature columns."""
    for velocities in (False, True):
        ds = make_dataset(FeatureSpec("thesis", velocities=velocities), clips=(("a", 5), ("b", 4)))
        fx, fy = tmp_path / f"fx{velocities}.csv", tmp_path / f"fy{velocities}.csv"
        cols = ["timestep"] + [f"f{j}" for j in range(ds.X.shape[1])]
        np.savetxt(fx, np.column_stack([ds.step, ds.X]), delimiter=",", fmt="%.9g", header=",".join(cols), comments="")
        np.savetxt(fy, np.column_stack([ds.step, ds.y]), delimiter=",", fmt="%.9g")  # no header at all
        back = import_csv(fx, fy)
        assert back.spec == FeatureSpec("thesis", velocities=velocities)
        assert_same(ds, back, runs=False)
        assert [r["rows"] for r in back.runs] == [5, 5, 4, 4]
    with pytest.raises(ValueError, match=r"fxFalse.csv line 1: 96 feature columns.*has 12"):
        import_csv(tmp_path / "fxFalse.csv", tmp_path / "fyFalse.csv", features=SUBSET)


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture
def small(tmp_path: Path) -> tuple[Path, Path]:
    """X.csv and y.csv of 8 rows (two runs), Hips only, no runs.json."""
    ds = make_dataset(FeatureSpec("thesis", bones=("Hips",)), clips=(("a", 4),))
    x, y = export_csv(ds, tmp_path)
    (tmp_path / "runs.json").unlink()
    return x, y


def replace_line(path: Path, lineno: int, new: str) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = new
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "line, message",
    [
        ("3,1,2,abc,4,5,6", r"X.csv line 4, column 4 \(Hips.err_pos.z\): 'abc' is not a number"),
        ("3,1,2,,4,5,6", r"X.csv line 4, column 4 \(Hips.err_pos.z\): '' is not a number"),
        ("3,1,2,3,4,5", r"X.csv line 4: 6 columns, expected 7"),
        ("3,1,2,3,4,5,6,7", r"X.csv line 4: 8 columns, expected 7"),
        ("3,1,2,3,nan,5,6", r"X.csv line 4, column 5 \(Hips.err_rot.x\): value nan is not finite"),
        ("3,1,2,3,4,-inf,6", r"X.csv line 4, column 6 \(Hips.err_rot.y\): value -inf is not finite"),
        ("3,1,2,3,4,1e39,6", r"X.csv line 4, column 6 \(Hips.err_rot.y\): value inf is not finite"),
        ("2.5,1,2,3,4,5,6", r"X.csv line 4, column 1 \(step\): step 2.5 is not an integer"),
    ],
)
def test_bad_values_name_file_line_column(small, line, message):
    x, y = small
    replace_line(x, 4, line)
    with pytest.raises(ValueError, match=message):
        import_csv(x, y)


def test_mismatches_between_x_and_y(small):
    x, y = small
    replace_line(y, 6, "7," + ",".join(["0"] * 6))  # step 4 (first row of run 2) -> 7
    with pytest.raises(ValueError, match=r"step column differs at data row 4: .*X.csv line 6, column 1 has 0; .*y.csv line 6, column 1 has 7"):
        import_csv(x, y)
    write(y, "\n".join(y.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(ValueError, match=r"X.csv has 8 data rows but .*y.csv has 7"):
        import_csv(x, y)


def test_bad_headers(small, tmp_path: Path):
    x, y = small
    header = x.read_text().splitlines()[0]
    replace_line(x, 1, header.replace("Hips.err_rot.x", "Hips.err_rotx"))
    with pytest.raises(ValueError, match=r"X.csv line 1, column 5: header 'Hips.err_rotx' is not an actnet column name"):
        import_csv(x, y)
    replace_line(x, 1, header.replace("Hips.err_rot.x", "Hips.err_rot.y"))
    with pytest.raises(ValueError, match=r"X.csv line 1, column 5: header 'Hips.err_rot.y', expected 'Hips.err_rot.x'"):
        import_csv(x, y)
    replace_line(x, 1, header)
    replace_line(y, 1, y.read_text().splitlines()[0].replace("Hips", "Head"))
    with pytest.raises(ValueError, match=r"y.csv line 1, column 2: header 'Head.vel.x', expected 'Hips.vel.x'"):
        import_csv(x, y)
    with pytest.raises(ValueError, match="empty"):
        import_csv(write(tmp_path / "e.csv", ""), y)
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        import_csv(tmp_path / "nope.csv", y)
    odd = write(tmp_path / "odd.csv", "step,a,b,c\n0,1,2,3\n")
    with pytest.raises(ValueError, match=r"odd.csv line 1: 3 feature columns"):
        import_csv(odd, odd)


def test_runs_json_must_fit(tmp_path: Path):
    ds = make_dataset()
    x, y = export_csv(ds, tmp_path)
    side = json.loads((tmp_path / "runs.json").read_text())
    with pytest.raises(ValueError, match="dt=0.01 disagrees"):
        import_csv(x, y, dt=0.01)
    with pytest.raises(ValueError, match="features='rotvec' disagrees"):
        import_csv(x, y, features="rotvec")
    side["rows"] += 1
    (tmp_path / "runs.json").write_text(json.dumps(side))
    with pytest.raises(ValueError, match=r"runs.json says 135 rows, the CSV files hold 134"):
        import_csv(x, y)
    (tmp_path / "runs.json").write_text("{\n  oops")
    with pytest.raises(ValueError, match=r"runs.json line 2, column 3: invalid JSON"):
        import_csv(x, y)


def test_export_refuses_non_finite(tmp_path: Path):
    ds = make_dataset()
    ds.y[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"y row 3, column 'Hips.vel.z' is nan"):
        export_csv(ds, tmp_path)
    assert not list(tmp_path.iterdir())


def test_contact_ranges_in_runs_json(tmp_path: Path):
    ds = make_dataset()
    ds.contact[:] = False
    ds.contact[[0, 1, 2, 10, len(ds) - 1]] = True
    x, y = export_csv(ds, tmp_path)
    side = json.loads((tmp_path / "runs.json").read_text())
    assert side["contact_ranges"] == [[0, 3], [10, 11], [len(ds) - 1, len(ds)]]
    assert np.array_equal(import_csv(x, y).contact, ds.contact)
    side["contact_ranges"].append([5, len(ds) + 1])
    (tmp_path / "runs.json").write_text(json.dumps(side))
    with pytest.raises(ValueError, match=r"runs.json: contact_ranges\[3\]"):
        import_csv(x, y)
