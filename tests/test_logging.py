"""MCAP logging and Rerun: what a run writes reads back exactly, survives SIGKILL and Ctrl-C, and replays."""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli, run_cli_in_process
from mcap_order import message_order
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rigsim import load_scenario, run
from rigsim.engine.signals import channel_of
from rigsim.outputs.mcaplog import McapLog, read_log
from rigsim.simulation.scenario import shipped_scenarios
from rigsim.simulation.simulator import FLUSH_EVERY_S

REPO = Path(__file__).resolve().parent.parent
RERUN = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A short run with feedback and GRNN on, through the CLI (in this process), with its log and an
    in-memory twin."""
    out = tmp_path_factory.mktemp("log") / "run"
    sets = ["duration_s=0.6", "stages=[]"]
    res = run_cli_in_process("run", "learning_trajectory", "--out", str(out), "--no-figures",
                  *[a for s in sets for a in ("--set", s)])
    assert res.returncode == 0, res.stderr
    twin = run(load_scenario("learning_trajectory", sets))  # deterministic: the same numbers
    return out, twin


def test_mcap_reads_back_with_the_official_reader(logged_run):
    out, twin = logged_run
    sc = twin.scenario
    counts, first = {}, {}
    with open(out / "log.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            first.setdefault(channel.topic, decoded)
        summary = reader.get_summary()
    expected_topics = {channel_of(n)[0] for n in twin.signals if n != "time_s"} | {"/grnn"}
    assert set(counts) == expected_topics | {"/rig/scene", "/rig/tf", "/rig/forces"}  # + the 3D scene
    n = round(sc.duration_s * sc.log_rate_Hz)
    for topic, c in counts.items():
        if topic.startswith("/rig/"):
            continue  # test_the_log_holds_the_rig_in_3d_with_foxglove_schemas
        if topic == "/grnn":
            assert c == pytest.approx(sc.duration_s * sc.controllers.grnn.weights_log_rate_Hz, abs=1)
        else:
            assert c == n, topic
    # one name: topic + "/" + field is the signal's name (not /ema1 field rod_position_m)
    assert first["/ema1/rod"].position_m == twin.signals["ema1/rod/position_m"][0]
    assert first["/force_fight"].true_N == twin.signals["force_fight/true_N"][0]
    for topic, msg in first.items():
        if topic.startswith("/rig/"):
            continue  # the Foxglove scene, not signals
        for field in msg.DESCRIPTOR.fields_by_name:
            name = f"{topic[1:]}/{field}"
            assert name in twin.signals or name in twin.arrays, name
    assert summary.statistics.message_count == sum(counts.values())


def test_mcap_values_equal_the_in_memory_signals(logged_run):
    out, twin = logged_run
    d = read_log(out / "log.mcap")
    assert d["complete"] and d["metadata"]["run_status"]["status"] == "completed"
    for name in twin.signals:
        if name == "time_s":
            got = d["topics"]["/ema1/rod"]["log_time_ns"] * 1e-9
            assert np.allclose(got, twin.signals["time_s"], atol=1e-9)
            continue
        topic, field = channel_of(name)
        assert np.array_equal(d["topics"][topic][field], twin.signals[name]), name
    W = np.asarray(d["topics"]["/grnn"]["weights_m"])
    assert np.array_equal(W, twin.arrays["grnn/weights_m"])


def test_bulk_message_records_are_byte_for_byte_what_the_mcap_writer_writes(tmp_path):
    """The bulk path (BulkMessages) against the writer's own add_message, on two blocks of two channels
    with a series and events merged in by log time: one before the first sample, some between samples and
    at a sample's time, one later than its block (written with the next) and one after the last block
    (written at close)."""
    names = ["time_s", "ema1/rod/position_m", "ema1/force_N", "surface/deflection_rad"]
    rng = np.random.default_rng(3)
    blocks = [(np.arange(k, k + 50) * 1e-3, rng.normal(size=(50, 4))) for k in (10, 60)]
    series = [np.array([0.005, 0.0105, 0.020, 0.0495, 0.0615]), np.array([0.0705, 0.109, 0.2])]
    weights = [rng.normal(size=(len(ts), 3)) for ts in series]
    events = [[{"time_s": 0.0302, "kind": "fault", "what": "jam"}], [{"time_s": 0.0603, "kind": "alarm", "what": "a"}]]
    files = []
    for bulk in (True, False):
        log = McapLog(tmp_path / f"{bulk}.mcap", names, {"m": {"k": "v"}}, series=("grnn/weights_m",))
        assert log._bulk is not None  # the installed mcap writer is one the bulk path knows
        if not bulk:
            log._bulk = None
        for (t, rows), ts, w, ev in zip(blocks, series, weights, events):
            log.write_series("grnn/weights_m", ts, w)
            log.write_events(ev)
            log.write_block(t, rows)
        log.close("completed")
        files.append((tmp_path / f"{bulk}.mcap").read_bytes())
        assert message_order(tmp_path / f"{bulk}.mcap") == {"messages": 100 * 3 + 8 + 2, "chunks": 3,
                                                          "out_of_order_in_chunk": 0, "out_of_order_in_file": 0}
    assert files[0] == files[1]
    d = read_log(tmp_path / "True.mcap")
    np.testing.assert_array_equal(d["topics"]["/ema1"]["force_N"], np.concatenate([b[1][:, 2] for b in blocks]))
    np.testing.assert_array_equal(d["topics"]["/grnn"]["log_time_ns"], np.round(np.concatenate(series) * 1e9))
    assert d["other_topics"]["/events"]["sequence"] == [0, 1] and d["complete"]
    with open(tmp_path / "True.mcap", "rb") as f:  # the summary's statistics and the message indices agree
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 310 and summary.statistics.message_start_time == 5_000_000
        assert summary.statistics.message_end_time == 200_000_000
        by_index = [(m.log_time, c.topic) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert [t for t, _ in by_index] == sorted(t for t, _ in by_index)
    assert len(by_index) == 310


def test_mcap_metadata_and_attachment(logged_run):
    out, twin = logged_run
    d = read_log(out / "log.mcap")
    meta = d["metadata"]["rigsim"]
    assert meta["version"] and meta["seed"] == str(twin.scenario.seed)
    assert tomllib.loads(meta["scenario_toml"])["name"] == "learning_trajectory"
    assert tomllib.loads(meta["rig_toml"])["surface"]["lever_arm_m"] == twin.rig.surface.lever_arm_m
    assert '"surface_clearance_m": 5e-05' in d["metadata"]["ground_truth"]["ema1"]
    assert d["attachments"]["model.xml"].decode() == (out / "model.xml").read_text()


def _start_run(out: Path, duration: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rigsim.apps.cli", "run", "uncompensated", "--out", str(out),
                             "--no-figures", "--set", f"duration_s={duration}"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_log(parent: Path, min_bytes: int = 200_000, timeout: float = 120.0) -> Path:
    t0 = time.time()
    while time.time() - t0 < timeout:
        logs = list(parent.glob(".*partial*/log.mcap"))
        if logs and logs[0].stat().st_size > min_bytes:
            return logs[0]
        time.sleep(0.2)
    raise AssertionError("no log grew")


def test_a_killed_run_keeps_its_log_up_to_the_last_flush(tmp_path, cli):
    proc = _start_run(tmp_path / "k", 60.0)
    log = _wait_for_log(tmp_path)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    d = read_log(log)
    assert not d["complete"]
    n = len(d["topics"]["/ema1"]["log_time_ns"])
    block = round(FLUSH_EVERY_S * 1000.0)
    assert n >= block and n % block == 0  # whole flushed blocks, nothing torn
    # the data is the run's own: a fresh run of the same scenario gives the same first rows
    twin = run(load_scenario("uncompensated", [f"duration_s={n / 1000.0 + 0.01}"]))
    assert np.array_equal(d["topics"]["/ema1"]["force_N"], twin.signals["ema1/force_N"][:n])
    res = cli("inspect", str(log))
    assert res.returncode == 0 and "INCOMPLETE" in res.stdout


@pytest.mark.skipif(os.name != "posix", reason="signals to a child process")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl_c", "sigterm"])
def test_ctrl_c_finishes_the_log_and_marks_the_run_interrupted(tmp_path, sig):
    """Ctrl-C, and SIGTERM (a batch system's or kill's) the same way: the log finished, exit 130."""
    out = tmp_path / "i"
    proc = _start_run(out, 60.0)
    _wait_for_log(tmp_path)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    assert proc.returncode == 130
    d = read_log(out / "log.mcap")
    assert d["complete"] and d["metadata"]["run_status"]["status"] == "interrupted"
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and 0 < m["duration_s"] < 60.0


def _rrd_rows(path: Path, component: str = "Scalars:scalars") -> dict[str, int]:
    """Rows per entity path of a component's columns (a prefix such as ``Cylinders3D:`` matches any of its
    columns), read through Rerun's Python API (``rerun.chunk.RrdReader``)."""
    import rerun.chunk as rrc

    rows: dict[str, int] = {}
    for chunk in rrc.RrdReader(path).stream():
        if any(f.name.startswith(component) for f in chunk.to_record_batch().schema):
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def _rrd_components(path: Path) -> dict[str, set[str]]:
    import rerun.chunk as rrc

    out: dict[str, set[str]] = {}
    for chunk in rrc.RrdReader(path).stream():
        out.setdefault(chunk.entity_path, set()).update(f.name for f in chunk.to_record_batch().schema
                                                        if ":" in f.name)
    return out


@pytest.mark.slow  # a live stream and a replay, each verified by rerun (tens of seconds); the default tier verifies
# each on its own (test_live_stream_to_a_recording_file, test_replay_to_rrd_verifies_and_matches_the_mcap)
def test_the_live_stream_and_the_replay_of_a_run_hold_the_same_entities(logged_run, tmp_path):
    """The same entities and components live and replayed (all-zero feedforward series included), each
    series named by its quantity and unit and coloured per EMA."""
    import rerun.chunk as rrc

    out, _ = logged_run
    live, replayed = tmp_path / "live.rrd", tmp_path / "replay.rrd"
    res = run_cli("run", "learning_trajectory", "--set", "duration_s=0.6", "--set", "stages=[]", "--no-figures",
              "--out", str(tmp_path / "r"), "--rerun-save", str(live))
    assert res.returncode == 0, res.stderr
    assert run_cli("replay", str(tmp_path / "r" / "log.mcap"), "--save", str(replayed)).returncode == 0
    a, b = _rrd_components(live), _rrd_components(replayed)
    assert set(a) == set(b) and a == b
    assert sum(1 for e in a if e.startswith("/series/") and "Scalars:scalars" in a[e]) >= 90
    names = {}
    for chunk in rrc.RrdReader(replayed).stream():
        batch = chunk.to_record_batch()
        if "SeriesLines:names" in batch.schema.names:
            names[chunk.entity_path] = (batch.column("SeriesLines:names")[0][0].as_py(),
                                        batch.column("SeriesLines:colors")[0][0].as_py()
                                        if "SeriesLines:colors" in batch.schema.names else None)  # a weight: Rerun's
    label, colour = names["/series/ema2/rod/position_m"]
    assert label == "EMA 2 rod position [m]"  # short: the sentence is the entity's description
    assert colour != names["/series/ema1/rod/position_m"][1]  # one colour per EMA


def test_replay_to_rrd_verifies_and_matches_the_mcap(logged_run, tmp_path):
    out, twin = logged_run
    rrd = tmp_path / "replay.rrd"
    res = run_cli("replay", str(out / "log.mcap"), "--save", str(rrd))
    assert res.returncode == 0, res.stderr
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, timeout=120).returncode == 0
    rows = _rrd_rows(rrd)
    d = read_log(out / "log.mcap")
    for name in twin.signals:
        if name == "time_s":
            continue
        topic, field = channel_of(name)
        assert rows.get(f"/series/{name}") == len(d["topics"][topic][field]), name
    n_w = np.asarray(d["topics"]["/grnn"]["weights_m"]).shape
    assert rows.get("/series/grnn/weights_m/00") == n_w[0] and f"/series/grnn/weights_m/{n_w[1] - 1:02d}" in rows
    # the 3D rig: every moving body posed at 30 frames/s, the link loads as arrows, the geometry static
    frames = round(twin.scenario.duration_s * 30)
    poses = _rrd_rows(rrd, "Transform3D:translation")
    for body in ("surface", "ema1_housing", "ema1_rod", "ema2_rotor"):
        assert abs(poses.get(f"/rig/{body}", 0) - frames) <= 1, body
    assert abs(_rrd_rows(rrd, "Arrows3D:vectors").get("/rig/forces/ema1", 0) - frames) <= 1
    assert "/rig/ema1_housing/ema1_housing_body" in _rrd_rows(rrd, "Cylinders3D:")
    assert "/mismatch/surface/true" in _rrd_rows(rrd, "LineStrips3D:")


def test_live_stream_to_a_recording_file(tmp_path):
    rrd = tmp_path / "live.rrd"
    res = run_cli("run", "chirp", "--set", "duration_s=0.3", "--out", str(tmp_path / "c"), "--no-figures",
              "--rerun-save", str(rrd))
    assert res.returncode == 0, res.stderr
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, timeout=120).returncode == 0
    rows = _rrd_rows(rrd)
    assert rows["/series/force_fight/true_N"] == 300


def test_live_stream_into_a_running_viewer_server(tmp_path):
    """`--rerun-addr` connects to a running gRPC server (here a headless `rerun --serve-grpc`)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # a new process group: the `rerun` entry point starts the viewer binary as a child, so the whole group
    # is ended (terminating the entry point alone would leave the binary running, one per test run)
    server = subprocess.Popen([RERUN, "--serve-grpc", "--port", str(port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        time.sleep(2.0)
        res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", "run", "chirp", "--set", "duration_s=0.2",
                              "--out", str(tmp_path / "c"), "--no-figures",
                              "--rerun-addr", f"rerun+http://127.0.0.1:{port}/proxy"],
                             cwd=REPO, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    assert not _processes_with(f"--port {port}", timeout=5.0)  # nothing of the server left


def _processes_with(text: str, timeout: float, env_marker: str | None = None) -> list[int]:
    """PIDs whose command line contains ``text`` (and, with ``env_marker``, whose environment holds that
    ``NAME=value``: the processes a test's own command started, not another test's), after waiting up to
    ``timeout`` for them to go."""
    t0 = time.time()
    while True:
        found = []
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit():
                try:
                    cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                    if env_marker is not None and text in cmd:
                        if env_marker.encode() not in (proc / "environ").read_bytes().split(b"\0"):
                            continue
                except OSError:
                    continue
                if text in cmd:
                    found.append(int(proc.name))
        if not found or time.time() - t0 > timeout:
            return found
        time.sleep(0.2)


@pytest.mark.skipif(os.name != "posix", reason="signals to a child process")
def test_ctrl_c_in_a_staged_run_stops_every_stage(tmp_path):
    """Ctrl-C in the first stage of a staged scenario: no later stage runs on the half-trained network,
    the folder holds what ran, status interrupted, exit 130."""
    import json

    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", "rigsim.apps.cli", "run", "learning_trajectory", "--out", str(out),
                             "--no-figures"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not list(tmp_path.glob(".*partial*/learn/log.mcap")) or \
            list(tmp_path.glob(".*partial*/learn/log.mcap"))[0].stat().st_size < 200_000:
        assert time.time() - t0 < 120 and proc.poll() is None
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    assert proc.returncode == 130, proc.stderr.read()
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and list(m["stages"]) == ["learn"]
    assert not (out / "playback").exists()


def test_a_viewer_without_a_display_is_refused_at_once(tmp_path, logged_run):
    """--rerun (and replay without --save) on a machine without a display: exit 2 within seconds,
    saying what works there, nothing left (not a wait forever for a viewer that never comes up)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    for args in (["run", "uncompensated", "--rerun", "--set", "duration_s=0.05", "--out", str(tmp_path / "r")],
                 ["replay", str(logged_run[0] / "log.mcap")]):
        t0 = time.time()
        res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", *args], capture_output=True, text=True, cwd=REPO,
                             env=env, timeout=60)
        assert res.returncode == 2 and "no display" in res.stderr and "--rerun-save" in res.stderr, res.stderr
        assert time.time() - t0 < 30
    assert not list(tmp_path.iterdir())


def test_the_spawned_viewer_listens_on_loopback_unless_asked():
    """Rerun's own spawn listens on 0.0.0.0 (every interface): rigsim's binds to 127.0.0.1 unless the
    user asks (--rerun-bind). Checked on the viewer binary's own report, started without a usable display
    (it listens, then exits: winit finds no X server)."""
    import socket

    from rigsim.outputs.viewer import viewer_command

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = dict(os.environ, DISPLAY=":987", WAYLAND_DISPLAY="")
    for bind in ("127.0.0.1", "0.0.0.0"):
        for _ in range(10):  # it sometimes gives up on the window before its server is up: start it again
            res = subprocess.run(viewer_command(port, bind), capture_output=True, text=True, env=env, timeout=60,
                                 start_new_session=True)
            assert "Failed to open connection to X server" in res.stderr  # and ended (its exit code is 0 then)
            listening = re.findall(r"Listening for gRPC connections on (\S+):(\d+)", res.stderr)
            if listening:
                break
        assert listening == [(bind, str(port))], res.stderr[-2000:]
    assert "--bind" in viewer_command() and viewer_command()[viewer_command().index("--bind") + 1] == "127.0.0.1"
    assert not _processes_with(f"--port {port}", timeout=5.0)


def test_a_viewer_that_cannot_open_a_window_is_refused_at_once(tmp_path):
    """A display that is set but unusable: the viewer listens for a moment, then exits; rigsim does not
    stream into it (and wait): exit 2 with the viewer's own reason, nothing left, no process."""
    marker = f"RIGSIM_TEST_MARKER={os.getpid()}-{time.time_ns()}"  # this test's viewer, not the screen test's
    env = dict(os.environ, DISPLAY=":987", WAYLAND_DISPLAY="", **dict([marker.split("=", 1)]))
    t0 = time.time()
    res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", "run", "uncompensated", "--rerun",
                          "--set", "duration_s=0.05", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    msg = " ".join(res.stderr.split())
    assert res.returncode == 2 and "the Rerun viewer exited at start" in msg and "X server" in msg, res.stderr
    assert "--rerun-save" in msg and time.time() - t0 < 60
    assert not list(tmp_path.iterdir())
    assert not _processes_with("rerun_cli --port", timeout=5.0, env_marker=marker)


def test_the_log_holds_the_rig_in_3d_with_foxglove_schemas(logged_run):
    """Foxglove's 3D panel shows the rig: the log holds foxglove.SceneUpdate (the
    bodies' geometry, once) and foxglove.FrameTransforms (every body's pose at 30 frames/s): read with
    the official mcap reader and the schemas stored in the file; each pose is checked against MuJoCo's
    kinematics of the logged joint positions, and every channel numbers its messages from 0."""
    import mujoco

    out, twin = logged_run
    msgs: dict[str, list] = {}
    sequences: dict[str, list[int]] = {}
    with open(out / "log.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            sequences.setdefault(channel.topic, []).append(message.sequence)
            if channel.topic.startswith("/rig/"):
                msgs.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
    for topic, seq in sequences.items():
        assert seq == list(range(len(seq))), topic
    model = mujoco.MjModel.from_xml_string((out / "model.xml").read_text())
    bodies = [model.body(b).name for b in range(1, model.nbody)]
    (schema, _, scene), = msgs["/rig/scene"]
    assert schema == "foxglove.SceneUpdate"
    ents = {e.id: e for e in scene.entities}
    with_geoms = {model.body(int(model.geom_bodyid[g])).name for g in range(model.ngeom)} - {"world"}
    assert with_geoms <= set(ents) and all(ents[b].frame_locked and ents[b].frame_id == b for b in with_geoms)
    n_prims = sum(len(e.cubes) + len(e.cylinders) + len(e.spheres) for e in scene.entities)
    n_capsules = int(np.sum(model.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE))
    assert n_prims == model.ngeom + 2 * n_capsules  # a capsule is a cylinder and two spheres

    tfs = msgs["/rig/tf"]
    assert {s for s, _, _ in tfs} == {"foxglove.FrameTransforms"}
    assert abs(len(tfs) - round(twin.scenario.duration_s * 30)) <= 1
    d = mujoco.MjData(model)
    sig = twin.signals
    q = {j: int(model.joint(j).qposadr[0]) for j in ("surface_hinge", "ema1_housing_slide", "ema1_rod_slide",
                                                       "ema2_housing_slide", "ema2_rod_slide")}
    for _, t_ns, m in tfs[::3]:
        assert [tf.child_frame_id for tf in m.transforms] == bodies
        assert {tf.parent_frame_id for tf in m.transforms} == {"world"}
        k = int(np.argmin(np.abs(sig["time_s"] - t_ns * 1e-9)))
        d.qpos[:] = 0.0
        d.qpos[q["surface_hinge"]] = sig["surface/deflection_rad"][k]
        for e in ("ema1", "ema2"):
            d.qpos[q[f"{e}_housing_slide"]] = 1000.0 * sig[f"{e}/housing/position_m"][k]  # drawn x1000
            d.qpos[q[f"{e}_rod_slide"]] = sig[f"{e}/rod/position_m"][k]
        mujoco.mj_kinematics(model, d)
        for tf in m.transforms:
            b = model.body(tf.child_frame_id).id
            if tf.child_frame_id.endswith("_rotor"):
                continue  # the rotor's angle follows the rod through the screw: position only
            np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], d.xpos[b], atol=1e-12)
            np.testing.assert_allclose([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z], d.xquat[b],
                                       atol=1e-12)
    forces = msgs["/rig/forces"]
    assert len(forces) == len(tfs) and {e.id for e in forces[0][2].entities} == {"force/ema1", "force/ema2"}


def test_rerun_reads_the_foxglove_transforms_of_the_log_as_its_own(logged_run):
    """Rerun's own MCAP importer (through its Python API, rerun.chunk.McapReader) maps the log's
    foxglove.FrameTransforms to Transform3D with the rig's parent and child frames."""
    import rerun.chunk as rrc

    out, twin = logged_run
    children: dict[str, int] = {}
    for chunk in rrc.McapReader(out / "log.mcap", timeline_type="duration").stream():
        if chunk.entity_path == "/rig/tf" and chunk.num_rows > 1:
            cols = chunk.to_record_batch().to_pydict()
            assert {p[0] for p in cols["Transform3D:parent_frame"]} == {"world"}
            for c in cols["Transform3D:child_frame"]:
                children[c[0]] = children.get(c[0], 0) + 1
    frames = round(twin.scenario.duration_s * 30)
    for body in ("surface", "ema1_housing", "ema1_rod", "ema2_rotor"):
        assert abs(children.get(body, 0) - frames) <= 1, (body, children)


def test_inspect_and_replay_refuse_what_is_not_a_log(cli, logged_run, tmp_path):
    """`inspect` of a file that is not a log, of a folder and of a corrupted chunk (CRCValidationError)
    says each for what it is: not "INCOMPLETE ... the run did not finish" with exit 0, not a traceback."""
    out, _ = logged_run
    (tmp_path / "notes.txt").write_text("not a log\n")
    (tmp_path / "empty.mcap").write_bytes(b"")
    for args, says in ((["inspect", str(tmp_path / "notes.txt")], "not an MCAP file"),
                       (["inspect", str(tmp_path / "empty.mcap")], "it is empty"),
                       (["inspect", str(out)], "a folder, not a log"),
                       (["replay", str(out), "--save", str(tmp_path / "r.rrd")], "a folder, not a log")):
        res = cli(*args)
        assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
    from mcap.reader import make_reader

    with open(out / "log.mcap", "rb") as f:  # the middle of a chunk past the first: its records' bytes
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = chunks[len(chunks) // 2]
    assert len(chunks) > 1
    data = bytearray((out / "log.mcap").read_bytes())
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    (tmp_path / "damaged.mcap").write_bytes(bytes(data))
    res = cli("inspect", str(tmp_path / "damaged.mcap"))
    assert res.returncode == 2 and "CORRUPTED (" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert "/ema1/rod" in res.stdout  # what came before the damaged chunk is shown


def test_the_installed_mcap_is_one_the_bulk_writer_was_checked_against(tmp_path):
    """rigsim.outputs.mcap_bulk writes into the mcap writer's private chunk builder: another mcap must
    fail here, not fall back silently to the slow path."""
    import importlib.metadata

    from mcap.writer import Writer

    from rigsim.outputs.mcap_bulk import MCAP_CHECKED, BulkMessages, Sequences

    version = tuple(int(x) for x in importlib.metadata.version("mcap").split(".")[:2])
    assert MCAP_CHECKED[0] <= version <= MCAP_CHECKED[1], f"mcap {version}: check mcap_bulk, then MCAP_CHECKED"
    with open(tmp_path / "x.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        assert BulkMessages.attach(w, {}, Sequences()) is not None
        w.finish()


def _log_channels(path: Path) -> set[str]:
    with open(path, "rb") as f:
        return {c.topic for c in make_reader(f).get_summary().channels.values()}


# 0.6 s past the last fault's onset: blocks of 0.25 s on both sides of it, the 3D frames, the GRNN's
# series samples and the events all merged in
@pytest.mark.parametrize("name", shipped_scenarios())
def test_every_shipped_scenarios_log_is_in_log_time_order(name, tmp_path):
    """In file order, no message's log time is below one before it, in its chunk or in the file
    (``mcap doctor --strict-message-order``), read with the official mcap reader, on every shipped
    scenario's log (each stage's), short runs."""
    duration = max([0.0] + [f.onset_s for f in load_scenario(name).faults]) + 0.6
    out = tmp_path / name
    res = run_cli_in_process("run", name, "--out", str(out), "--no-figures", "--set", f"duration_s={duration:g}")
    assert res.returncode == 0, res.stderr
    stages = load_scenario(name).stages
    for log in [out / st.name / "log.mcap" for st in stages] if stages else [out / "log.mcap"]:
        order = message_order(log)
        assert order["chunks"] >= 3 and order["messages"] > 1000, order
        assert order["out_of_order_in_chunk"] == 0 and order["out_of_order_in_file"] == 0, (log, order)
        topics = _log_channels(log)
        assert {"/rig/tf", "/rig/forces"} <= topics  # the 3D frames are among the merged messages
        sc = load_scenario(log.parent / "scenario.toml")
        if sc.faults:  # the events too
            assert "/events" in topics, topics


@pytest.mark.slow
@pytest.mark.parametrize("name", ["learning_trajectory", "triplex_fault"])
def test_full_length_logs_are_in_log_time_order(name, tmp_path):
    """The learning trajectory's stages at full length (90 s of learning: the GRNN's series merged in) and
    the triplex with its faults (events): no message out of log-time order, in its chunk or in the file."""
    out = tmp_path / name
    res = run_cli_in_process("run", name, "--out", str(out), "--no-figures")
    assert res.returncode == 0, res.stderr
    stages = load_scenario(name).stages
    for log in [out / st.name / "log.mcap" for st in stages] if stages else [out / "log.mcap"]:
        order = message_order(log)
        assert order["messages"] > 100_000, order
        assert order["out_of_order_in_chunk"] == 0 and order["out_of_order_in_file"] == 0, (log, order)
