"""rigsim export: every signal and series round-trips exactly through .mat, HDF5, CSV and Parquet, with units."""

import json

import numpy as np
import pytest

from rigsim.outputs.export import export, load

from conftest import run_cli_in_process


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "run"
    res = run_cli_in_process("run", "learning_trajectory", "--set", "duration_s=0.3", "--set", "stages=[]",
                  "--set", "controllers.grnn.weights_log_rate_Hz=100.0", "--out", str(out), "--no-figures")
    assert res.returncode == 0, res.stderr
    return out


def test_mat_round_trips_every_signal_and_series_with_units(run_folder):
    from scipy.io import loadmat

    (path,) = export(run_folder, "mat", run_folder / "x.mat")
    m = loadmat(path, simplify_cells=True)
    run = load(run_folder)
    assert run["series"], "the GRNN's weights are in the run"
    for group, data in (("signals", run["signals"]), ("series", run["series"])):
        for name, v in data.items():
            node, units = m[group], m["units"]
            for part in name.split("/"):
                node, units = node[part], units[part]
            np.testing.assert_array_equal(np.asarray(node).reshape(v.shape), v, err_msg=name)
            units = units if isinstance(units, str) else ""  # MATLAB's empty string loads as an empty array
            assert units == run["catalogue"].get(name, {}).get("unit", ""), name
    assert m["units"]["ema1"]["rod"]["position_m"] == "m"
    assert "learning_trajectory" in m["scenario_toml"] and json.loads(m["metrics_json"])["status"] == "completed"


def test_hdf5_round_trips_with_units_and_descriptions(run_folder):
    h5py = pytest.importorskip("h5py")
    (path,) = export(run_folder, "h5", run_folder / "x.h5")
    run = load(run_folder)
    with h5py.File(path) as f:
        for group, data in (("signals", run["signals"]), ("series", run["series"])):
            for name, v in data.items():
                ds = f[f"{group}/{name}"]
                np.testing.assert_array_equal(ds[()], v, err_msg=name)
                assert ds.attrs["unit"] == run["catalogue"].get(name, {}).get("unit", "")
                assert ds.attrs["description"] == run["catalogue"].get(name, {}).get("description", "")
        assert "rig" in f.attrs["rig_toml"] or f.attrs["rig_toml"]


def test_csv_and_parquet_round_trip_the_log_rate_signals(run_folder):
    import pyarrow.parquet as pq

    run = load(run_folder)
    (csv,) = export(run_folder, "csv", run_folder / "x.csv")
    header = csv.read_text().splitlines()[0].split(",")
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    for k, col in enumerate(header):
        name, unit = col.rsplit(" [", 1)
        np.testing.assert_array_equal(data[:, k], run["signals"][name], err_msg=name)  # 17 digits: exact
        assert unit[:-1] == run["catalogue"][name]["unit"]
    (pqf,) = export(run_folder, "parquet", run_folder / "x.parquet")
    t = pq.read_table(pqf)
    assert set(t.column_names) == set(run["signals"])
    for name in t.column_names:
        np.testing.assert_array_equal(t[name].to_numpy(), run["signals"][name], err_msg=name)
        assert t.schema.field(name).metadata[b"unit"].decode() == run["catalogue"][name]["unit"]


def test_a_staged_run_exports_a_file_per_stage_and_a_non_run_is_refused(tmp_path):
    out = tmp_path / "staged"
    res = run_cli_in_process("run", "triplex", "--set", "duration_s=0.05", "--out", str(out), "--no-figures")
    assert res.returncode == 0, res.stderr
    res = run_cli_in_process("export", str(out), "--format", "mat", "--out", str(tmp_path / "mats"))
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "mats").iterdir()) == ["feedback.mat", "uncompensated.mat"]
    res = run_cli_in_process("export", str(tmp_path), "--format", "csv")
    assert res.returncode == 2 and "not a rigsim run folder" in res.stderr
    assert not list(tmp_path.glob(".*partial*")) and not list((tmp_path / "mats").glob(".*partial*"))
