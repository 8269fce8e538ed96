"""rigsim export: every signal and series round-trips exactly through .mat, HDF5, CSV and Parquet, with units."""

import json
import shutil
import subprocess
import tomllib

import numpy as np
import pytest

from rigsim.outputs.export import ascii_escaped, ascii_text, export, load, units_path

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
            assert units == ascii_text(run["catalogue"].get(name, {}).get("unit", "")), name
    assert m["units"]["ema1"]["rod"]["position_m"] == "m"
    assert m["units"]["surface"]["hinge_moment_N_m"] == "N*m"
    assert m["descriptions"]["surface"]["deflection_rad"] == "aileron deflection delta"
    assert "learning_trajectory" in m["scenario_toml"] and json.loads(m["metrics_json"])["status"] == "completed"
    # every string of the file is ASCII; the texts' escapes parse to the run's own values
    texts = [m["scenario_toml"], m["rig_toml"], m["metrics_json"]]

    def leaves(node):
        return [x for v in node.values() for x in leaves(v)] if isinstance(node, dict) else [node]

    assert all(isinstance(x, str) and x.isascii() for x in texts + leaves(m["units"]) + leaves(m["descriptions"])
               if isinstance(x, str))
    assert tomllib.loads(m["scenario_toml"]) == tomllib.loads(run["scenario_toml"])
    assert tomllib.loads(m["rig_toml"]) == tomllib.loads(run["rig_toml"])
    assert json.loads(m["metrics_json"]) == json.loads(run["metrics_json"])


def test_ascii_text_transliterates_the_catalogue_and_ascii_escaped_keeps_the_values():
    """The .mat export's ASCII: one function, one table, the cases of the signal catalogue."""
    assert ascii_text("N·m") == "N*m" and ascii_text("aileron deflection δ") == "aileron deflection delta"
    assert ascii_text("∫(ΔF* − ΔF) of the PI") == "int(DeltaF* - DeltaF) of the PI"
    assert ascii_text("e = y - C x̂") == "e = y - C x_hat" and ascii_text("weights Θ") == "weights Theta"
    assert ascii_text("20 µm") == "20 um" and ascii_text("N·m/(rad·s⁻¹)") == "N*m/(rad*s^-1)"
    assert ascii_text("ω₀², café, r × θ") == "omega_0^2, cafe, r x theta" and ascii_text("☃") == "<U+2603>"
    assert ascii_text("plain ASCII [m/s]") == "plain ASCII [m/s]"
    toml_text, json_text = 'd = "20 µm at EMA 1 ☃ 😀"\n', json.dumps({"d": "δ 😀"}, ensure_ascii=False)
    for text, language, parse in ((toml_text, "toml", tomllib.loads), (json_text, "json", json.loads)):
        escaped = ascii_escaped(text, language)
        assert escaped.isascii() and parse(escaped) == parse(text), (language, escaped)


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
    csv, units = export(run_folder, "csv", run_folder / "x.csv")
    assert units == units_path(csv) == run_folder / "x.units.csv"
    header = csv.read_text().splitlines()[0].split(",")
    assert header[0] == "time_s" and set(header) == set(run["signals"])  # the Python keys alone
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    for k, name in enumerate(header):
        np.testing.assert_array_equal(data[:, k], run["signals"][name], err_msg=name)  # 17 digits: exact
    import csv as csv_module

    with open(units, newline="", encoding="utf-8") as f:
        rows = list(csv_module.reader(f))
    assert rows[0] == ["name", "unit", "description"] and [r[0] for r in rows[1:]] == header
    for name, unit, description in rows[1:]:
        assert (unit, description) == (run["catalogue"][name]["unit"], run["catalogue"][name]["description"])
    assert ["surface/hinge_moment_N_m", "N·m"] == [r[:2] for r in rows if r[0] == "surface/hinge_moment_N_m"][0]
    (pqf,) = export(run_folder, "parquet", run_folder / "x.parquet")
    t = pq.read_table(pqf)
    assert set(t.column_names) == set(run["signals"])
    for name in t.column_names:
        np.testing.assert_array_equal(t[name].to_numpy(), run["signals"][name], err_msg=name)
        assert t.schema.field(name).metadata[b"unit"].decode() == run["catalogue"][name]["unit"]


def test_the_guides_pandas_reading_of_the_csv_export(run_folder):
    """docs/guide/logs.md: pandas reads the CSV's columns by the Python keys, as floats, and its units by
    name from the file beside it."""
    import pandas as pd
    run = load(run_folder)
    csv, units_csv = export(run_folder, "csv", run_folder / "p.csv")
    df = pd.read_csv(csv)
    units = pd.read_csv(units_csv, index_col="name")["unit"]
    assert list(df.columns)[0] == "time_s" and set(df.columns) == set(run["signals"])
    assert all(pd.api.types.is_numeric_dtype(df[c]) for c in df.columns)  # numbers (a column of whole numbers: int64)
    np.testing.assert_array_equal(df["force_fight/true_N"].to_numpy(), run["signals"]["force_fight/true_N"])
    assert units["force_fight/true_N"] == "N" and units["surface/hinge_moment_N_m"] == "N·m"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("octave-cli") is None,
                    reason="GNU Octave (octave-cli) is not on PATH: apt-get install octave (.ci/run installs it)")
def test_gnu_octave_reads_every_unit_of_the_mat_export_as_its_ascii_text(run_folder, tmp_path):
    """GNU Octave loads the .mat export and prints every unit and description by path; each equals the
    catalogue's, transliterated (ascii_text), and the scenario text is whole."""
    (path,) = export(run_folder, "mat", tmp_path / "run.mat")
    run = load(run_folder)
    script = tmp_path / "units.m"
    script.write_text(r"""1;
function walk(prefix, node, fid)
  if isstruct(node)
    for f = fieldnames(node)'
      walk([prefix "/" f{1}], node.(f{1}), fid);
    end
  else
    fprintf(fid, "%s\t%s\n", prefix(2:end), node);
  end
end
args = argv();
r = load(args{1});
fid = fopen(args{2}, "w");
walk("", r.units, fid);
fprintf(fid, "--\n");
walk("", r.descriptions, fid);
fclose(fid);
fid = fopen(args{3}, "w"); fputs(fid, r.scenario_toml); fclose(fid);
printf("units.surface.hinge_moment_N_m = %s\n", r.units.surface.hinge_moment_N_m);
printf("descriptions.surface.deflection_rad = %s\n", r.descriptions.surface.deflection_rad);
""")
    res = subprocess.run(["octave-cli", "--no-gui", "--quiet", "--norc", str(script), str(path), str(tmp_path / "u.txt"),
                          str(tmp_path / "s.toml")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    print(res.stdout)
    assert "units.surface.hinge_moment_N_m = N*m\n" in res.stdout
    units_part, descriptions_part = (tmp_path / "u.txt").read_bytes().decode("ascii").split("--\n")
    names = list(run["signals"]) + list(run["series"])
    for part, k in ((units_part, 0), (descriptions_part, 1)):
        got = dict(line.split("\t", 1) for line in part.splitlines())
        assert set(got) == set(names)
        for name in names:
            assert got[name] == ascii_text(run["catalogue"].get(name, {}).get(("unit", "description")[k], "")), name
    assert tomllib.loads((tmp_path / "s.toml").read_text()) == tomllib.loads(run["scenario_toml"])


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
