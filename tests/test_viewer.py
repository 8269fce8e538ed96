"""The Rerun viewer as a person sees it: one colour per EMA in the 3D rig, the plots and the figures; a
style per quantity within a plot; short labels with units and the sentence beside them; a fixed range
for a numerically constant plot; the identified GRNN surface as it learns; and the viewer itself,
started on a replayed recording under Xvfb, rendering it."""

import json
from collections import defaultdict

import numpy as np
import pytest
from conftest import run_cli, run_cli_in_process

import viewer_screen
from rigsim.outputs import palette, viewer
from rigsim.outputs.mcaplog import read_log


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """A short learning run (feedback and GRNN on) through the CLI, and its replay into a recording."""
    out = tmp_path_factory.mktemp("viewer") / "run"
    res = run_cli_in_process("run", "learning_trajectory", "--out", str(out), "--no-figures",
                             "--set", "duration_s=0.6", "--set", "stages=[]")
    assert res.returncode == 0, res.stderr
    rrd = out.parent / "replay.rrd"
    res = run_cli("replay", str(out / "log.mcap"), "--save", str(rrd))
    assert res.returncode == 0, res.stderr
    return out, rrd


def _read(rrd):
    """{entity: {component column: first value}} of the static chunks, and {entity: [(sim_time, row)]} of
    the identified surface's LineStrips3D, read with Rerun's own reader (rerun.chunk.RrdReader)."""
    import rerun.chunk as rrc

    static: dict[str, dict] = defaultdict(dict)
    surfaces = []
    for chunk in rrc.RrdReader(rrd).stream():
        b = chunk.to_record_batch()
        if "sim_time" not in b.schema.names:
            for f in b.schema.names:
                if f != "rerun.controls.RowId":
                    static[chunk.entity_path][f] = b.column(f)[0].as_py()
        elif chunk.entity_path == "/mismatch/surface/identified":
            t = b.column("sim_time").cast("int64").to_pylist()  # a duration in ns
            strips = b.column("LineStrips3D:strips").to_pylist()
            surfaces += list(zip(t, strips))
    return static, surfaces


def _rgb(u32: int) -> tuple[int, int, int]:  # Rerun's packed RGBA
    return (u32 >> 24) & 255, (u32 >> 16) & 255, (u32 >> 8) & 255


def test_one_colour_per_ema_in_the_3d_rig_the_plots_and_the_figures(replayed):
    from matplotlib.colors import to_rgb

    from rigsim.outputs import figures

    static, _ = _read(replayed[1])
    seen = set()
    for k, e in ((1, "ema1"), (2, "ema2")):
        housing = _rgb(static[f"/rig/{e}_housing/{e}_housing_body"]["Cylinders3D:colors"][0])
        horn = _rgb(static[f"/rig/surface/{e}_horn"]["Capsules3D:colors"][0])
        measured = _rgb(static[f"/series/{e}/load_cell/force_N"]["SeriesLines:colors"][0])  # the base colour
        assert housing == horn == measured == palette.ema_rgb(k), e
        assert tuple(round(255 * c) for c in to_rgb(figures.EMA_COLOURS[k - 1])) == housing
        # every series of the EMA in its colour, lighter or darker by its kind
        for name, cols in static.items():
            if name.startswith(f"/series/{e}/") and "SeriesLines:colors" in cols:
                assert _rgb(cols["SeriesLines:colors"][0]) == palette.styled(housing, cols["kind"][0])[0], name
        seen.add(housing)
    assert len(seen) == 2
    # the log's Foxglove scene (the official mcap reader, Foxglove's schema) in the same colours
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader

    with open(replayed[0] / "log.mcap", "rb") as f:
        (_, _, m), = make_reader(f).iter_messages(topics=["/rig/scene"])
    ents = {e.id: e for e in SceneUpdate.FromString(m.data).entities}
    for k, e in ((1, "ema1"), (2, "ema2")):
        c = ents[f"{e}_housing"].cylinders[0].color
        assert tuple(round(255 * v) for v in (c.r, c.g, c.b)) == palette.ema_rgb(k)


def test_a_distinct_style_per_quantity_within_each_plot_and_short_labels(replayed):
    out, rrd = replayed
    static, _ = _read(rrd)
    d = read_log(out / "log.mcap")
    names = [f"{tp[1:]}/{f}" for tp, cols in d["topics"].items() for f in cols
             if f != "log_time_ns" and tp.startswith(("/ema", "/force_fight", "/feedback", "/feedforward", "/truth"))]
    views = viewer.series_views(names, None, ("ema1", "ema2"))
    for view, series in views.items():
        styles = [(static[f"/series/{n}"]["SeriesLines:colors"][0], static[f"/series/{n}"]["SeriesLines:widths"][0])
                  for n in series]
        assert len(series) >= 1 and len(set(styles)) == len(styles), (view, dict(zip(series, styles)))
    # the force fight: true darker and wider than measured, the reference lighter and thinner
    ff = {k: static[f"/series/force_fight/{k}_N"] for k in ("true", "measured", "reference")}
    lightness = {k: sum(_rgb(v["SeriesLines:colors"][0])) for k, v in ff.items()}
    assert lightness["true"] < lightness["measured"] < lightness["reference"]
    assert ff["true"]["SeriesLines:widths"][0] > ff["measured"]["SeriesLines:widths"][0] > ff["reference"]["SeriesLines:widths"][0]
    # short labels: the quantity and its unit; the sentence in the entity's description
    cat = {c["name"]: c for c in json.loads((out / "signals.json").read_text())}
    for name in names + ["grnn/weights_m/00"]:
        cols = static[f"/series/{name}"]
        label = cols["SeriesLines:names"][0]
        sig = cat.get(name) or cat["grnn/weights_m"]
        assert len(label) <= 40 and label.endswith(f"[{sig['unit']}]"), (name, label)
        assert cols["description"][0] == sig["description"], name  # controllers' signals too
    assert static["/series/ema2/rod/position_m"]["SeriesLines:names"][0] == "EMA 2 rod position [m]"
    assert static["/series/feedback/correction_m"]["SeriesLines:names"][0] == "feedback correction [m]"
    assert "| `ema1/rod/position_m` | EMA 1 rod position [m] |" in static["/run/signals"]["TextDocument:text"][0]


def test_the_identified_surface_is_logged_as_the_network_learns(replayed):
    out, rrd = replayed
    _, surfaces = _read(rrd)
    t_w = read_log(out / "log.mcap")["topics"]["/grnn"]["log_time_ns"] * 1e-9
    times = np.array(sorted(t for t, _ in surfaces)) * 1e-9  # durations read back in ns
    assert len(times) == len(t_w) >= 10  # at each sample of the weights (20 Hz here)
    np.testing.assert_allclose(times, np.sort(t_w), atol=1e-9)
    first, last = (np.array([p for strip in s for p in strip]) for _, s in (min(surfaces), max(surfaces)))
    assert np.ptp(last[:, 2] - first[:, 2]) > 0  # the surface moved: it learnt


def test_a_numerically_constant_plot_gets_a_fixed_range():
    """A constant with rounding noise (the injected mismatch of a run without learning: -20 µm ± 2e-19 m)
    gets a range around it, not an auto-range into its last bits; a plot with a varying series keeps the
    auto-range; all zeros get a range too."""
    stats = {"truth/mismatch_m": (-2e-5 - 2e-19, -2e-5 + 1e-19), "ema1/rod/position_m": (-0.01, 0.02),
             "force_fight/true_N": (-300.0, 200.0), "force_fight/reference_N": (0.0, 0.0),
             "grnn/weights_m/00": (0.0, 0.0), "grnn/weights_m/01": (0.0, 0.0)}
    units = {n: n.rsplit("_", 1)[1] for n in stats}
    views = {"mismatch": ["truth/mismatch_m"], "force fight": ["force_fight/true_N", "force_fight/reference_N"],
             "weights": ["grnn/weights_m/00", "grnn/weights_m/01"], "positions": ["ema1/rod/position_m"]}
    r = viewer.constant_ranges(views, stats, units)
    assert set(r) == {"mismatch", "weights"}
    lo, hi = r["mismatch"]
    assert lo < -2e-5 < hi and hi - lo >= 2e-5  # the value in the middle, at a scale one can read
    assert r["weights"][0] < 0.0 < r["weights"][1]


def test_the_replay_sends_the_constant_plots_range_in_its_blueprint(tmp_path, monkeypatch):
    """End to end: a run without learning replayed; its 'corrections vs true mismatch' plot holds only the
    injected mismatch, constant: the blueprint the replay sends fixes that plot's range."""
    out = tmp_path / "u"
    res = run_cli_in_process("run", "uncompensated", "--out", str(out), "--no-figures", "--set", "duration_s=0.2")
    assert res.returncode == 0, res.stderr
    sent = []
    real = viewer.blueprint
    monkeypatch.setattr(viewer, "blueprint", lambda *a, **k: sent.append(k.get("y_ranges")) or real(*a, **k))
    viewer.replay(out / "log.mcap", save=str(tmp_path / "u.rrd"))
    assert len(sent) == 1 and set(sent[0]) == {"corrections vs true mismatch"}
    m = np.load(out / "signals.npz")["truth/mismatch_m"]
    lo, hi = sent[0]["corrections vs true mismatch"]
    assert lo < m.min() <= m.max() < hi


@pytest.mark.skipif(viewer_screen.missing() is not None, reason=str(viewer_screen.missing()))
def test_the_viewer_starts_on_a_replayed_recording_and_renders_it(replayed, tmp_path):
    """The viewer under Xvfb (software Vulkan) opens the replayed recording and draws it: its screenshot
    is not blank and shows both EMAs' colours; the viewer and Xvfb are ended, none left behind."""
    from PIL import Image

    png = tmp_path / "shot.png"
    res = viewer_screen.screenshot(replayed[1], png, size=(1280, 800))
    assert not viewer_screen.left_running([res["xvfb"], res["viewer"]])
    assert res["code"] == 0 and png.exists(), res["stderr"][-3000:]
    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert a.std() > 10.0  # not blank
    for k in (1, 2):  # the EMAs' lines and housings drawn in their colours
        near = np.abs(a - np.array(palette.ema_rgb(k))).max(axis=2) <= 20
        assert near.sum() > 200, k
