"""`rigsim compare`: measured rig data against a run. The measured data here are generated: a run of a
rig whose surface attachments are 30 % softer (and another noise seed), exported, renamed, shifted in
time — and the comparison has to find the lag and the stiffness."""

import csv
import json
import math

import numpy as np
import pytest
import scipy.io

from rigsim.apps.compare import Measured, estimate_lag_s, load_measured
from rigsim.base.errors import ScenarioError

CHIRP = ["--set", "controllers.force_fight_reference.duration_s=8.0", "--set", "duration_s=9.5"]


def test_the_lag_is_found_to_a_fraction_of_a_sample():
    t = np.arange(0, 6, 1e-3)
    f = 0.5 * t + 3 * t ** 2  # a chirp: one sharp correlation peak
    sim = np.sin(2 * np.pi * f)
    for lag in (0.137, -0.2503, 0.00042):
        tm = np.arange(0.3, 5.5, 1 / 1500.0)  # another rate, another start
        meas = np.interp(tm - lag, t, sim)
        assert estimate_lag_s(t, sim, tm, meas) == pytest.approx(lag, abs=5e-5)


def test_measured_files_are_read_with_a_map_and_bad_ones_refused(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("t [s],F1 [N]\n0.0,1.0\n0.001,2.0\n0.002,3.0\n")
    m = load_measured(p, {"time_s": "t", "ema1/load_cell/force_N": "F1"})
    assert m.signals["ema1/load_cell/force_N"].tolist() == [1.0, 2.0, 3.0] and m.time_s[-1] == 0.002
    scipy.io.savemat(tmp_path / "m.mat", {"signals": {"time_s": np.arange(4) * 1e-3,
                                                      "ema1": {"force_N": np.arange(4.0)}}})
    m = load_measured(tmp_path / "m.mat", {}, known=("time_s", "ema1/force_N"))  # rigsim's own MAT layout
    assert m.signals["ema1/force_N"].tolist() == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ScenarioError, match="no column ema1/force_N=F9"):
        load_measured(p, {"time_s": "t", "ema1/force_N": "F9"})
    with pytest.raises(ScenarioError, match="no time column"):
        load_measured(p, {"ema1/force_N": "F1"})
    p.write_text("t,F1\n0.0,1.0\n0.001,nan\n0.002,3.0\n")
    with pytest.raises(ScenarioError, match="NaN or inf"):
        load_measured(p, {"time_s": "t", "ema1/force_N": "F1"})
    p.write_text("t,F1\n0.0,1.0\n0.0,2.0\n0.002,3.0\n")
    with pytest.raises(ScenarioError, match="increasing"):
        load_measured(p, {"time_s": "t", "ema1/force_N": "F1"})
    (tmp_path / "b.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="not a text CSV"):
        load_measured(tmp_path / "b.csv", {"time_s": "t"})
    assert isinstance(m, Measured)


@pytest.mark.slow
def test_compare_finds_a_softer_attachment_in_measured_chirp_data(cli, tmp_path):
    """The comparison finds a perturbed stiffness. The 'measured' run has both
    surface attachments at 0.7 and its own noise seed, is exported to CSV, given a rig's column names and
    a 137 ms time offset; the comparison, on the load cells' ΔF as a real rig measures it, finds the lag
    to 0.1 ms and the stiffness scale within 2 %. The nominal rig measured with another seed
    is found at 1 within 1 %."""
    nominal, softer, same = tmp_path / "nominal", tmp_path / "softer", tmp_path / "same"
    assert cli("run", "chirp", *CHIRP, "--out", str(nominal), "--no-figures").returncode == 0
    assert cli("run", "chirp", *CHIRP, "--set", "seed=5", "--set", "imperfections.ema1.surface_stiffness_scale=0.7",
               "--set", "imperfections.ema2.surface_stiffness_scale=0.7", "--out", str(softer),
               "--no-figures").returncode == 0
    assert cli("run", "chirp", *CHIRP, "--set", "seed=6", "--out", str(same), "--no-figures").returncode == 0
    cols = {"time_s": "t", "force_fight/reference_N": "dF_ref", "force_fight/measured_N": "dF_meas",
            "ema1/load_cell/force_N": "F1", "ema2/load_cell/force_N": "F2"}
    for run, lag in ((softer, 0.137), (same, -0.05)):
        assert cli("export", str(run), "--format", "csv", "--out", str(tmp_path / f"{run.name}.csv")).returncode == 0
        with open(tmp_path / f"{run.name}.csv") as f:
            rows = list(csv.reader(f))
        idx = [rows[0].index(name) for name in cols]  # the export's headers: the names
        with open(tmp_path / f"rig_{run.name}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(list(cols.values()))
            for r in rows[1:]:
                v = [float(r[i]) for i in idx]
                v[0] += lag
                w.writerow([repr(x) for x in v])
    maps = [a for n, c in cols.items() for a in ("--map", f"{n}={c}")]
    found = {}
    for run, lag in ((softer, 0.137), (same, -0.05)):
        out = tmp_path / f"cmp_{run.name}"
        res = cli("compare", str(nominal), str(tmp_path / f"rig_{run.name}.csv"), *maps, "--out", str(out))
        assert res.returncode == 0, res.stderr
        c = json.loads((out / "comparison.json").read_text())
        assert c["lag_s"] == pytest.approx(lag, abs=1e-4) and c["aligned_on"] == "force_fight/reference_N"
        fr = c["frequency_response"]
        found[run.name] = fr["fit"]["scale"]
        assert (out / "compare_signals.png").stat().st_size > 10_000 and (out / "compare_frf.png").exists()
        assert fr["output"] == "force_fight/measured_N" and fr["frequencies"] > 100
    assert found["softer"] == pytest.approx(0.7, rel=0.02)
    assert found["same"] == pytest.approx(1.0, rel=0.01)
    # the softer rig's bandwidth is lower, and the comparison says so
    c = json.loads((tmp_path / "cmp_softer" / "comparison.json").read_text())["frequency_response"]
    assert c["bandwidth_3db_measured_Hz"] < c["bandwidth_3db_simulated_Hz"] - 2.0
    # into an existing folder: refused, nothing changed
    res = cli("compare", str(nominal), str(tmp_path / "rig_softer.csv"), *maps, "--out", str(tmp_path / "cmp_softer"))
    assert res.returncode == 2 and "exists" in res.stderr
    assert math.isfinite(found["softer"])


def test_compare_force_replaces_only_a_folder_rigsim_made_and_never_the_run(tmp_path):
    """--out with --force: a user's folder is refused and left as it is, the run being compared too."""
    from rigsim.apps.compare import Measured, write

    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text("{}")
    measured = Measured(source="m.csv", time_s=np.arange(3.0), signals={})
    with pytest.raises(ScenarioError, match="rigsim did not make"):
        write(run, measured, mine, force=True)
    assert (mine / "thesis.tex").read_text() == "mine"
    for out in (run, tmp_path):
        with pytest.raises(ScenarioError, match="holds the run being compared"):
            write(run, measured, out, force=True)
    assert (run / "metrics.json").read_text() == "{}"


def test_a_run_without_force_fight_excitation_aligns_on_a_varying_signal(cli, tmp_path):
    """uncompensated has ΔF* = 0 throughout: the comparison aligns on the first preferred signal that
    varies (the measured force fight), and a run against its own export matches at zero lag."""
    from rigsim.apps.compare import compare
    from rigsim.outputs.export import export

    run = tmp_path / "u"
    assert cli("run", "uncompensated", "--set", "duration_s=0.3", "--out", str(run), "--no-figures").returncode == 0
    csv_path, _ = export(run, "csv")  # the signals, and their units beside
    measured = load_measured(csv_path, {}, known=("time_s", "force_fight/measured_N", "force_fight/reference_N"))
    assert np.ptp(measured.signals["force_fight/reference_N"]) == 0 and len(measured.time_s) > 100
    out, _ = compare(run, measured)
    assert out["aligned_on"] == "force_fight/measured_N" and abs(out["lag_s"]) < 1e-6
    # the sub-sample lag refinement leaves a lag under a microsecond; re-sampling the step-wise load-cell
    # signal there moves it by a few 1e-5 of its RMS
    assert out["signals"]["force_fight/measured_N"]["rms_difference_relative"] < 1e-3
    flat = Measured(source="flat.csv", time_s=measured.time_s,
                    signals={"force_fight/reference_N": measured.signals["force_fight/reference_N"]})
    with pytest.raises(ScenarioError, match="flat.csv: no signal both sides have varies"):
        compare(run, flat)
