"""Figures that say what the metrics say and hide nothing: the force-fight peak of N EMAs in the metric,
the title and the axis; numerically constant series on a fixed range; sweeps that tell a null metric
from a failed point; and, through matplotlib's own layout (tests/figure_layout.py), no text cut off or
over another and no legend over the data — in a few figures here, in every figure of every shipped
scenario in the slow tier."""

import math
import re

import numpy as np
import pytest
from figure_layout import checking_layout, layout_problems

from rigsim import load_scenario, run
from rigsim.simulation.metrics import force_fight_peak


@pytest.fixture(scope="module")
def triplex():
    """Three EMAs with the PI feedback, a short run (0.6 s)."""
    return run(load_scenario("triplex", ["duration_s=0.6", "stages=[]", "controllers.feedback.enabled=true"]))


def _z(forces: dict) -> dict:
    """Each EMA's force against the mean of the others, from the forces themselves."""
    total = sum(forces.values())
    return {e: v - (total - v) / (len(forces) - 1) for e, v in forces.items()}


def test_the_peak_of_n_emas_is_the_largest_of_every_ema_and_sample_not_the_worst_rms_emas():
    """EMA 1 fights steadily (the worst RMS), EMA 3 once and hard (the peak): the peak is EMA 3's."""
    from rigsim.simulation.metrics import compute_metrics

    t = np.arange(2001) * 1e-3
    forces = {"ema1": 3000.0 + 300.0 * np.sin(2 * np.pi * t), "ema2": np.full_like(t, 2800.0),
              "ema3": 2900.0 + 2500.0 * np.exp(-((t - 1.3) / 0.01) ** 2)}
    z = _z(forces)
    signals = {"time_s": t, "force_fight/true_N": z["ema1"], "force_fight/measured_N": z["ema1"],
               "truth/mismatch_m": np.zeros_like(t)}
    for e, f in forces.items():
        signals[f"{e}/force_N"], signals[f"{e}/rod/position_m"] = f, 0.01 * np.sin(2 * np.pi * t)
    rms = {e: float(np.sqrt(np.mean(v ** 2))) for e, v in z.items()}
    assert max(rms, key=rms.get) == "ema1" and rms["ema1"] > rms["ema3"]
    m = compute_metrics(signals, load_scenario("triplex"), 1.0, "completed")
    assert m["force_fight_rms_N"] == pytest.approx(rms["ema1"], rel=1e-12)  # the RMS: the worst EMA's
    peak = max(float(np.max(np.abs(v))) for v in z.values())
    assert m["force_fight_max_abs_N"] == pytest.approx(peak, rel=1e-12) and peak > 2 * np.max(np.abs(z["ema1"]))
    p = force_fight_peak(signals)
    assert p.ema == "ema3" and p.abs_N == m["force_fight_max_abs_N"] and p.time_s == pytest.approx(1.3)


def test_the_force_fight_figure_says_the_metrics_and_holds_the_peak(triplex, tmp_path):
    from rigsim.outputs.figures import force_fight
    import matplotlib.pyplot as plt

    z = _z({e: triplex.signals[f"{e}/force_N"] for e in triplex.builds})
    m, p = triplex.metrics, force_fight_peak(triplex.signals)
    assert m["force_fight_max_abs_N"] == pytest.approx(max(float(np.max(np.abs(v))) for v in z.values()), rel=1e-12)
    saved = {}
    real_close = plt.close
    try:
        plt.close = lambda fig=None: saved.setdefault("fig", fig)
        with checking_layout() as found:
            force_fight(triplex, tmp_path / "force_fight.png")
    finally:
        plt.close = real_close
    assert found == {f"{tmp_path.name}/force_fight.png": []}
    fig = saved["fig"]
    try:  # its title's numbers are the metrics' (as printed), its marked peak too, inside the axis
        title = fig.axes[0].get_title().replace("\n", " ")  # wrapped to its axes
        rms_t, peak_t = map(float, re.search(r"RMS ([\d.]+) N, peak ([\d.]+) N", title).groups())
        assert (rms_t, peak_t) == (round(m["force_fight_rms_N"], 1), round(m["force_fight_max_abs_N"], 1))
        ax = fig.axes[1]
        marked = [line for line in ax.get_lines() if line.get_label().startswith("peak ")]
        assert len(marked) == 1 and f"EMA {p.ema[3:]}" in marked[0].get_label()
        assert float(re.search(r"peak ([\d.]+) N", marked[0].get_label()).group(1)) == peak_t
        lo, hi = ax.get_ylim()
        assert lo < marked[0].get_ydata()[0] < hi and abs(marked[0].get_ydata()[0]) == p.abs_N
        drawn = {line.get_label() for line in ax.get_lines()}
        assert {f"EMA {k} true z_{k}" for k in (1, 2, 3)} <= drawn  # every EMA's force fight, not EMA 1's alone
    finally:
        plt.close(fig)


def test_two_emas_keep_the_peak_of_delta_f():
    r = run(load_scenario("uncompensated", ["duration_s=0.2"]))
    dF = r.signals["force_fight/true_N"]
    assert r.metrics["force_fight_max_abs_N"] == float(np.max(np.abs(dF)))
    assert force_fight_peak(r.signals).ema is None


def test_the_stages_figure_labels_each_stage_with_its_metric(monkeypatch, tmp_path):
    from rigsim.outputs import figures
    from rigsim.simulation.stages import run_stages

    results = run_stages(load_scenario("triplex", ["duration_s=0.3"]))
    labels = []
    real = figures.plot_line
    monkeypatch.setattr(figures, "plot_line", lambda ax, t, y, *a, **kw: (labels.append(kw.get("label")),
                                                                        real(ax, t, y, *a, **kw))[1])
    figures.stages_force_fight(results, tmp_path / "stages.png")
    for (name, r), label in zip(results, labels):
        assert label == f"{name}: RMS {r.metrics['force_fight_rms_N']:.1f} N"  # the console's number


def test_the_layout_check_finds_cut_text_overlap_and_a_legend_on_data():
    """The checker itself: each fault it looks for, made on purpose, is found; a clean figure passes."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot(np.linspace(0, 1, 50), np.linspace(0, 1, 50), label="a diagonal")
    ax.legend(loc="center")  # on the line
    ax.set_title("a title far too long to fit a four-inch figure, running off both of its edges")
    ax.text(0.1, 0.9, "one", transform=ax.transAxes)
    ax.text(0.1, 0.9, "two", transform=ax.transAxes)
    found = layout_problems(fig)
    assert any(p.startswith("text cut off") for p in found)
    assert any(p.startswith("texts over each other") and "'one'" in p for p in found)
    assert any(p.startswith("legend") for p in found)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0, 1], [0, 0.2], label="low")
    ax.legend(loc="upper left")
    ax.set_title("fits")
    fig.tight_layout()
    assert layout_problems(fig) == []
    plt.close(fig)


def test_save_moves_a_legend_off_the_data_and_wraps_a_long_title(tmp_path):
    import matplotlib.pyplot as plt

    from rigsim.outputs.figures import save

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3))
    for a in (a1, a2):
        t = np.linspace(0, 10, 400)
        for k in range(5):  # fills the axes: nowhere inside is free
            a.plot(t, np.sin(t + k), label=f"phase {k} rad")
        a.legend(loc="best")
        a.set_title("a title that is wider than its own axes and runs into its neighbour's")
    with checking_layout() as found:
        save(fig, tmp_path / "busy.png")
    assert found == {f"{tmp_path.name}/busy.png": []}


def test_a_numerically_constant_series_has_a_fixed_range_and_no_offset(tmp_path):
    import matplotlib.pyplot as plt

    from rigsim.outputs.figures import plot_line, save

    fig, (a1, a2) = plt.subplots(2, 1)
    t = np.linspace(0, 1, 500)
    plot_line(a1, t, 2.0 + 4e-8 * np.sin(40 * t))  # a held 2 kN·m with round-off
    plot_line(a2, t, np.zeros_like(t))
    real = plt.close
    try:
        plt.close = lambda f=None: None
        save(fig, tmp_path / "constant.png")
        assert a1.get_ylim() == pytest.approx((1.8, 2.2)) and a2.get_ylim() == (-1.0, 1.0)
        assert a1.yaxis.get_offset_text().get_text() == ""
    finally:
        plt.close = real
        plt.close(fig)


SWEEP_GRID = {"imperfections.ema1.surface_clearance_m": [0.0, 1e-4], "rig.rates.bus_latency_s": [1e-3, 7e-3]}


def _sweep_rows():
    (k1, v1), (k2, v2) = SWEEP_GRID.items()
    rows = [{k1: a, k2: b, "status": "completed", "force_fight_rms_N": 50.0 + 1e6 * a,
             "force_fight_rms_transitions_N": 80.0 if a else math.nan, "feedback_stable": b < 6e-3}
            for b in v2 for a in v1]
    rows[1]["status"] = "diverged"
    return rows


def test_a_sweep_heatmap_tells_not_computed_from_failed(tmp_path):
    import matplotlib.pyplot as plt

    from rigsim.outputs import figures

    kept = []
    real = plt.close
    try:
        plt.close = lambda fig=None: kept.append(fig)
        with checking_layout() as found:
            figures.sweep_figures(_sweep_rows(), list(SWEEP_GRID), ["force_fight_rms_transitions_N"], SWEEP_GRID,
                                  tmp_path, name="s")
    finally:
        plt.close = real
    assert all(v == [] for v in found.values()), found
    heat = kept[-1]
    cells = [t for t in heat.axes[0].texts]
    words = sorted(t.get_text() for t in cells)
    # 4 points: (0, 1 ms) not computed, (100 µm, 1 ms) failed, (0, 7 ms) not computed, (100 µm, 7 ms) unstable
    assert words == ["80\nunstable", "failed", "not\ncomputed", "not\ncomputed"]
    legend = [t.get_text() for ax in heat.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert legend == ["unstable design", "not computed (null metric)", "failed point"]
    summary = kept[0]
    assert "2 of 3 completed points not computed" in summary.texts[0].get_text()
    for fig in kept:
        real(fig)


def test_a_user_controllers_setting_is_swept_by_its_dotted_key(tmp_path):
    from rigsim.apps.sweep import load_sweep
    from rigsim.outputs import figures

    p = tmp_path / "k.toml"
    p.write_text('name = "k"\nbase = "imperfections"\n'
                 'set = { duration_s = 0.1, "controllers.custom" = [{ object = "examples.python_pi:factory", '
                 'settings = { correction_limit_m = 5e-4 } }] }\n'
                 '[grid]\n"controllers.custom[0].settings.correction_limit_m" = [1e-4, 2e-4, 4e-4]\n')
    sw = load_sweep(p)
    key = "controllers.custom[0].settings.correction_limit_m"
    assert [s["controllers"]["custom"][0]["settings"]["correction_limit_m"] for s in sw.scenarios] == [1e-4, 2e-4, 4e-4]
    assert [s["controllers"]["custom"][0]["object"] for s in sw.scenarios] == ["examples.python_pi:factory"] * 3
    assert sw.resolved_value(1, key) == 2e-4
    rows = [{key: sw.points[i][key], "status": "completed", "force_fight_rms_N": 30.0 + i} for i in range(3)]
    import matplotlib.pyplot as plt

    kept = []
    real = plt.close
    try:
        plt.close = lambda fig=None: kept.append(fig)
        figures.sweep_figures(rows, sw.varied, ["force_fight_rms_N"], {}, tmp_path, name="k")
    finally:
        plt.close = real
    ax = kept[0].axes[0]
    xs = np.concatenate([line.get_xdata() for line in ax.get_lines()])
    assert sorted(xs) == pytest.approx([100.0, 200.0, 400.0])  # in µm, a point each
    assert ax.get_xlabel() == "user controller 1 correction limit [µm]"
    real(kept[0])
    # the same sweep given as whole controller lists: one point per list, on a categorical axis by setting
    whole = [{"controllers.custom": [{"object": "examples.python_pi:factory", "settings": {"correction_limit_m": v}}],
              "status": "completed", "force_fight_rms_N": 30.0 + i} for i, v in enumerate((1e-4, 2e-4))]
    kept.clear()
    try:
        plt.close = lambda fig=None: kept.append(fig)
        figures.sweep_figures(whole, ["controllers.custom"], ["force_fight_rms_N"], {}, tmp_path, name="w")
    finally:
        plt.close = real
    ax = kept[0].axes[0]
    assert sorted(np.concatenate([line.get_ydata() for line in ax.get_lines()])) == [30.0, 31.0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["correction_limit_m=0.0001", "correction_limit_m=0.0002"]
    real(kept[0])
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\nbase = "imperfections"\n[grid]\n"controllers.custom[0].settings.k" = [1.0]\n')
    with pytest.raises(Exception, match=r"'custom' has no entry 0"):
        load_sweep(bad)


def test_a_run_and_its_controllers_figures_are_laid_out(triplex, tmp_path):
    """The default tier's share of the layout check (with force_fight.png above): the motors' figure (three
    panels of legends) and the PI's (a long title); every figure of every scenario: the slow tier."""
    from rigsim.outputs import figures

    with checking_layout() as found:
        figures.motors(triplex, tmp_path / "motors.png")
        figures.controller_figures(triplex, tmp_path)
    assert len(found) == 2 and all(v == [] for v in found.values()), found


def _short(name: str) -> list[str]:
    """Every stage 0.3 s, or past the last fault's onset by as much."""
    return [f"duration_s={max([0.0] + [f.onset_s for f in load_scenario(name).faults]) + 0.3:g}"]


def _all_shipped():
    from rigsim.simulation.scenario import shipped_scenarios

    return shipped_scenarios()


@pytest.mark.slow  # every figure of every shipped scenario (minutes)
@pytest.mark.parametrize("name", _all_shipped())
def test_every_figure_of_every_shipped_scenario_is_laid_out(name, tmp_path):
    from rigsim.outputs import runfolder
    from rigsim.outputs.figures import stages_force_fight
    from rigsim.simulation.stages import run_stages

    sc = load_scenario(name, _short(name))
    with checking_layout() as found:
        if sc.stages:
            results = run_stages(sc)
            for stage, r in results:
                (tmp_path / stage).mkdir()
                runfolder.write_figures(r, tmp_path / stage, parallel=False)
            for cls in {type(c): None for _, r in results for c in r.controllers}:
                cls.stage_figures(results, tmp_path)
            stages_force_fight(results, tmp_path / "stages_force_fight.png")
        else:
            runfolder.write_figures(run(sc), tmp_path, parallel=False)
    assert found and {k: v for k, v in found.items() if v} == {}
