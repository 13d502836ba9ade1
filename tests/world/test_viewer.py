"""``auvswarm export``: a short recording as MCAP, read back with the plain ``mcap`` reader
(and ``mcap-protobuf-support`` for the scenes): topics, schemas, one scene per tick, the
per-agent series equal to the recording's values, the cells from the true partition."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from agent import coverage
from world.truth import metrics
from world.tools.cli import main
from world.truth.recording import load_run
from world.truth.scenario import load_scenario
from world.truth.sim import density_of
from world.tools.viewer.live import parse_hostport
from world.tools.viewer.scene import AGENT_FIELDS, SWARM_FIELDS

REPO = Path(__file__).resolve().parents[2]
OBSTACLES = REPO / "scenarios" / "paper_obstacles.toml"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Experiment 3 for 4 s with 30 % packet loss and AUV 4 killed at 2 s, and its export."""
    tmp = tmp_path_factory.mktemp("viewer")
    run_dir, mcap = tmp / "run", tmp / "run.mcap"
    rc = main(["run", str(OBSTACLES), "--engine", "inproc", "--duration", "4", "--no-figures", "--out", str(run_dir),
               "--set", "faults.channel.dropout=0.3",
               "--set", 'faults.process=[{t_s = 2.0, agent = 4, action = "kill"}]'])
    assert rc == 0
    assert main(["export", str(run_dir), "--mcap", str(mcap)]) == 0
    return load_run(run_dir), mcap


def _read(mcap: Path, topics=None, decode=False):
    with open(mcap, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()] if decode else [])
        summary = r.get_summary()
        if decode:
            msgs = [(ch.topic, m.log_time, d) for _, ch, m, d in r.iter_decoded_messages(topics=topics)]
        else:
            msgs = [(ch.topic, m.log_time, m.data) for _, ch, m in r.iter_messages(topics=topics)]
    return summary, msgs


def test_topics_and_schemas(exported):
    run, mcap = exported
    summary, _ = _read(mcap)
    chans = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    n = run.n_agents
    expected = {"/scene", "/scene/static", "/swarm", "/channel", "/events", *(f"/agent/{i}" for i in range(n))}
    assert set(chans) == expected
    assert chans["/scene"][1].name == "foxglove.SceneUpdate" and chans["/scene"][0] == "protobuf"
    assert chans["/scene/static"][1].name == "foxglove.SceneUpdate"
    assert chans["/channel"][1].name == "foxglove.Log" and chans["/events"][1].name == "foxglove.Log"
    for i in range(n):
        enc, schema = chans[f"/agent/{i}"]
        assert enc == "json" and schema.name == "auvswarm.AgentState" and schema.encoding == "jsonschema"
        props = json.loads(schema.data)["properties"]
        assert list(props) == [name for name, _, _ in AGENT_FIELDS]
    assert chans["/swarm"][1].name == "auvswarm.SwarmState"
    assert list(json.loads(chans["/swarm"][1].data)["properties"]) == [name for name, _, _ in SWARM_FIELDS]


def test_one_scene_per_tick_in_simulated_time(exported):
    run, mcap = exported
    _, msgs = _read(mcap, topics=["/scene", "/scene/static"])
    scenes = [t for topic, t, _ in msgs if topic == "/scene"]
    assert scenes == [round(t * 1e9) for t in run.t]
    assert [t for topic, t, _ in msgs if topic == "/scene/static"] == [0]


def test_agent_series_equal_the_recording(exported):
    run, mcap = exported
    _, msgs = _read(mcap)
    n, K = run.n_agents, run.n_ticks
    series = {i: [json.loads(d) for topic, _, d in msgs if topic == f"/agent/{i}"] for i in range(n)}
    for i in range(n):
        rows = series[i]
        assert len(rows) == K
        assert [r["t"] for r in rows] == run.t.tolist()
        for name, rec in (("ratio", run.ratio), ("workload", run.workload), ("area_m2", run.area_m2),
                          ("slack", run.slack), ("h_min", run.h_min), ("info_age_s", run.info_age_s),
                          ("ux", run.u[..., 0]), ("uy", run.u[..., 1]), ("x", run.p[..., 0])):
            want = [None if not math.isfinite(x) else x for x in rec[:, i].tolist()]
            assert [r[name] for r in rows] == want, (i, name)
        assert [r["alive"] for r in rows] == run.alive[:, i].tolist()
    assert not run.alive[-1, 4] and run.alive[0, 4]  # the kill is in the export
    sw = [json.loads(d) for topic, _, d in msgs if topic == "/swarm"]
    _, cv = metrics.ratio_spread(run.ratio, run.alive)
    assert [r["ccost_cv"] for r in sw] == [None if not math.isfinite(x) else x for x in cv.tolist()]
    pair = metrics.pair_distance_min(run.p)
    assert [r["min_auv_distance_m"] for r in sw] == pytest.approx(pair.tolist(), rel=1e-12)
    assert sw[-1]["mad_m"] == pytest.approx(run.summary["mad_m"], rel=1e-12)
    assert sw[-1]["mod_m"] == pytest.approx(run.summary["mod_m"], rel=1e-12)


def test_logs_hold_every_delivery_drop_and_process_event(exported):
    run, mcap = exported
    _, msgs = _read(mcap, topics=["/channel", "/events"], decode=True)
    chan = [d.message for topic, _, d in msgs if topic == "/channel"]
    pk = run.packets
    assert len(chan) == int(np.count_nonzero(pk["kind"] != "send"))
    drops = pk[pk["kind"] == "drop"]
    assert len(drops) > 0
    assert sum(m.startswith("drop ") for m in chan) == len(drops)
    assert {m.rsplit(": ", 1)[1] for m in chan if m.startswith("drop ")} == set(drops["reason"].tolist())
    ev = [d.message for topic, _, d in msgs if topic == "/events"]
    assert len(ev) == len(run.events) and any("AUV 4: kill" in m for m in ev)


def test_scene_holds_the_swarm_and_the_true_partition(exported):
    run, mcap = exported
    s = load_scenario(OBSTACLES)
    _, msgs = _read(mcap, topics=["/scene", "/scene/static"], decode=True)
    static = [d for topic, _, d in msgs if topic == "/scene/static"][0]
    ids = {e.id for e in static.entities}
    assert ids == {"domain", "density", "obstacle0", "obstacle1", "obstacle2"}
    ob = {e.id: e for e in static.entities}["obstacle0"]
    ring = np.array([(q.x, q.y) for q in ob.lines[0].points])
    c, r = s.obstacles[0].center_m, s.obstacles[0].radius_m
    assert np.hypot(ring[:, 0] - c[0], ring[:, 1] - c[1]) == pytest.approx(r + s.safety.d_safe_m)
    scenes = [d for topic, _, d in msgs if topic == "/scene"]
    k = len(scenes) - 1
    last = {e.id: e for e in scenes[k].entities}
    assert set(last) == {f"auv{i}" for i in range(run.n_agents)}
    alive = run.alive[k]
    idx = np.flatnonzero(alive)
    part = coverage.partition(run.p[k, idx], np.full(idx.size, 600.0), density_of(s), s.domain.bounds_m, "full")
    for j, i in enumerate(idx):
        e = last[f"auv{i}"]
        assert (e.spheres[0].pose.position.x, e.spheres[0].pose.position.y) == tuple(run.p[k, i])
        assert e.spheres[0].size.x == s.safety.d_safe_m
        cell = [ln for ln in e.lines if ln.type == 2][0]  # LineList: the cell boundary
        pts = np.array([(q.x, q.y) for q in cell.points])
        want = np.concatenate([np.repeat(pl, 2, axis=0)[1:-1] for pl in part.cells[j].polylines()])
        assert pts == pytest.approx(want)
        assert e.cylinders[0].size.x == 2 * 600.0  # the sensing disk
    dead = last["auv4"]
    assert not alive[4] and not dead.cylinders and not dead.arrows and "(dead)" in dead.texts[0].text


def test_export_errors_are_one_line(exported, tmp_path, capsys):
    run, mcap = exported
    assert main(["export", str(run.run_dir), "--mcap", str(mcap)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--mcap: expected a file that does not exist yet" in err
    assert main(["export", str(tmp_path / "none"), "--mcap", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "expected a directory with recording.sqlite" in err
    assert not (tmp_path / "x.mcap").exists()


def test_layout_file_is_the_generated_one():
    import importlib.util

    spec = importlib.util.spec_from_file_location("docs_generate", REPO / "docs" / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (REPO / "docs" / "foxglove_layout.json").read_text()
    assert text == gen.foxglove_layout()
    lay = json.loads(text)
    flat = json.dumps(lay)
    assert '"panelType": "ThreeDee"' in flat and '"perspective": false' in flat
    for path in ("/agent/0.ratio", "/swarm.log10_ccost_cv", "/swarm.min_auv_distance_m", "/swarm.d_safe_m"):
        assert f'"{path}"' in flat


@pytest.mark.parametrize("text, want", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                        ("[::1]:80", ("::1", 80))])
def test_hostport(text, want):
    assert parse_hostport(text) == want


@pytest.mark.parametrize("text", ["abc", "70000", ":80", "host:", "-1"])
def test_hostport_rejects(text):
    with pytest.raises(ValueError, match="--foxglove: expected PORT or HOST:PORT"):
        parse_hostport(text)


def test_render_draws_the_scenes_from_the_messages(exported, tmp_path):
    """docs/render_mcap.py (the README's picture) reads what it draws from the file alone."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("render_mcap", REPO / "docs" / "render_mcap.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    run, mcap = exported
    static, scenes, swarm = mod.read_scenes(mcap, ["first", "last"])
    assert [lt for lt, _ in scenes] == [round(run.t[0] * 1e9), round(run.t[-1] * 1e9)]
    out = mod.render(mcap, tmp_path / "scenes.png")
    assert out.stat().st_size > 10_000


def test_a_taken_port_is_one_line_and_exit_1(tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = main(["run", str(OBSTACLES), "--engine", "inproc", "--duration", "0.1", "--no-figures",
                   "--out", str(tmp_path / "run"), "--foxglove", str(port)])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and f"--foxglove: cannot serve on 127.0.0.1:{port}" in err
    assert not (tmp_path / "run").exists()  # refused before the run started
