"""Figure helpers."""

import numpy as np
import pytest

from rigsim.outputs.figures import envelope


def test_envelope_keeps_every_runs_extremes_in_time_order():
    rng = np.random.default_rng(1)
    t = np.arange(90_001) * 1e-3
    y = np.sin(t) + rng.normal(0, 0.1, len(t))
    y[12_345] = 9.0  # a one-sample spike must survive
    te, ye = envelope(t, y, bins=2000)
    assert len(te) <= 2 * 2000 + 45 and np.all(np.diff(te) > 0)
    assert ye.max() == 9.0 and ye.min() == y.min()
    m = len(t) // 2000
    for k in (0, 777, 1999):  # each run's min and max are kept
        run = y[k * m:(k + 1) * m]
        kept = ye[(te >= t[k * m]) & (te <= t[(k + 1) * m - 1])]
        assert run.min() in kept and run.max() in kept
    short = np.arange(5000.0)
    assert envelope(short, short)[1] is short  # short series pass unchanged


def _staged_results():
    from rigsim.simulation.scenario import load_scenario
    from rigsim.simulation.stages import run_stages

    sc = load_scenario("learning_trajectory", ["duration_s=0.05"])
    return sc, run_stages(sc)


@pytest.mark.slow  # a staged GRNN run with every figure (tens of seconds); the default tier fails a stage's figures
# in the child (test_a_stage_whose_figures_fail_fails_the_folder_naming_it)
def test_a_staged_run_draws_each_stages_figures_in_a_child_process(tmp_path, monkeypatch):
    """Off the critical path: a stage's figures are drawn by a forked child while the next stage
    simulates (a thread would share the GIL and slow the next stage's simulation); the folder is the
    same, and no child is left."""
    import os

    from rigsim.outputs import runfolder

    sc, results = _staged_results()
    drawn = tmp_path / "pids"

    real = runfolder.write_figures

    def recording(result, folder, **kw):
        with open(drawn, "a") as f:
            f.write(f"{folder.name} {os.getpid()}\n")
        real(result, folder, **kw)

    monkeypatch.setattr(runfolder, "write_figures", recording)  # the forked child inherits it
    out = tmp_path / "run"
    out.mkdir()
    runfolder.write_stages(sc, results, out)
    pids = dict(line.split() for line in drawn.read_text().splitlines())
    assert set(pids) == {"learn", "playback", "feedback_only"}
    assert all(int(p) != os.getpid() for p in pids.values()) and len(set(pids.values())) == 3
    for stage in pids:
        assert (out / stage / "force_fight.png").stat().st_size > 10_000 and (out / stage / "metrics.json").exists()
    assert (out / "stages_identified.png").exists() and (out / "metrics.json").exists()
    import multiprocessing as mp

    assert not mp.active_children()


def test_a_stage_whose_figures_fail_fails_the_folder_naming_it(tmp_path, monkeypatch):
    import pytest

    from rigsim.outputs import runfolder

    sc, results = _staged_results()

    def broken(result, folder, **kw):
        raise RuntimeError("no figure today")

    monkeypatch.setattr(runfolder, "write_figures", broken)
    out = tmp_path / "run"
    out.mkdir()
    with pytest.raises(OSError, match="the figures of stage learn .*failed"):
        runfolder.write_stages(sc, results, out)
    assert not (out / "metrics.json").exists()  # nothing that looks complete


@pytest.mark.slow  # two CLI runs with figures and one in-process (tens of seconds)
def test_figures_come_as_200_dpi_png_or_as_vector_svg_and_pdf(cli, tmp_path):
    """200 dpi PNG by default, SVG (text kept as text) or PDF (fonts
    embedded as TrueType) with --figure-format, for the rig's figures and the controllers' alike."""
    from PIL import Image

    from rigsim.outputs import figure_output, figures
    from rigsim import load_scenario, run

    out = tmp_path / "svg"
    res = cli("run", "imperfections", "--set", "duration_s=0.1", "--set", "controllers.feedback.enabled=true",
              "--out", str(out), "--figure-format", "svg")
    assert res.returncode == 0, res.stderr
    files = sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".svg", ".pdf"))
    assert files and all(f.endswith(".svg") for f in files), files
    assert {"force_fight.svg", "feedback.svg"} <= set(files)  # the rig's and a controller's
    head = (out / "force_fight.svg").read_bytes()
    assert b"<svg" in head[:2000] and b"force fight" in head  # text, not paths
    r = run(load_scenario("imperfections", ["duration_s=0.1"]))
    try:
        for fmt in ("png", "pdf"):
            figure_output.set_output(fmt)
            path = figures.ALL["force_fight.png"](r, tmp_path / "force_fight.png")
            assert path.suffix == "." + fmt
            if fmt == "png":
                assert Image.open(path).info["dpi"] == pytest.approx((200, 200), abs=0.5)
            else:
                assert path.read_bytes().startswith(b"%PDF") and b"/FontFile2" in path.read_bytes()
    finally:
        figure_output.set_output("png")
    res = cli("run", "imperfections", "--set", "duration_s=0.1", "--out", str(tmp_path / "x"), "--figure-format", "jpg")
    assert res.returncode == 2 and "png" in res.stderr


def test_sweep_figures_speak_in_words_and_engineering_units():
    """Labels in words with units chosen by magnitude (50 µm, not a raw dotted key in SI, 0.00005), and
    log colours past 20x, so that one unstable row of kilonewtons does not dominate the scale."""
    from matplotlib.colors import LogNorm, Normalize

    from rigsim.outputs.figures import colour_norm, quantity

    assert quantity("imperfections.ema1.surface_clearance_m", [0.0, 5e-5, 2e-4]) == ("EMA 1 surface clearance [µm]", 1e6)
    assert quantity("rig.rates.bus_latency_s", [5e-4, 7e-3]) == ("bus latency [ms]", 1e3)
    assert quantity("force_fight_rms_N", [77.0, 2800.0]) == ("force fight rms [kN]", 1e-3)
    assert quantity("force_fight_rms_N", [77.0, 256.0]) == ("force fight rms [N]", 1.0)
    assert quantity("surface/hinge_moment_N_m", [2400.0])[0].endswith("[kN·m]")
    assert quantity("seed", [1, 2]) == ("seed", 1.0)
    assert isinstance(colour_norm([77.0, 120.0, 2800.0]), LogNorm)
    assert type(colour_norm([77.0, 256.0])) is Normalize and type(colour_norm([-1.0, 80.0])) is Normalize
