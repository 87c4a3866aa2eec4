"""``swarm view`` / ``swarm run --view``: the swarm live in Foxglove (issue 16).

Real swarms in real processes over Zenoh; a real WebSocket client speaking Foxglove's
protocol (tests/foxglove_client.py) subscribes by channel and checks what it gets against
the run's own trace. The viewer's CPU is measured in ``swarm bench`` (viewer_cpu_cores).
"""

from __future__ import annotations

import hashlib
import inspect
import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bus import keys
from bus.codec import encode_meas, encode_state
from sitl.scenario import load
from tests import helpers
from tests.foxglove_client import FoxgloveClient
from tools.view import LAYOUT_PATH, ViewModel, build_layout

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def digest(out: Path) -> str:
    z = np.load(out / "trace.npz")
    h = hashlib.sha256()
    for k in sorted(z.files):
        h.update(k.encode())
        h.update(np.ascontiguousarray(z[k]).tobytes())
    return h.hexdigest()


def point(p: dict) -> list[float]:
    """A protobuf Vector3 (zero fields are not on the wire)."""
    return [p.get("x", 0.0), p.get("y", 0.0), p.get("z", 0.0)]


def watch(out: Path, argv: list[str], topics: list[str], seconds: float) -> FoxgloveClient:
    """Start ``swarm run ... --view PORT``, subscribe to ``topics``, read until the run ends."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", *argv, "--out", str(out), "--quiet"]
        + ["--no-record", "--view", str(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=60.0)
        client.subscribe(topics, timeout=60.0)
        client.pump(seconds)
        client.close()
        _out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    return client


TOPICS = [
    "swarm/_view/scene",
    "swarm/_view/health",
    *(f"swarm/_view/agent/{i}" for i in (1, 2, 3, 4)),
    "swarm/agent/1/health",
    "swarm/plant/1/meas",
]


def test_paper_case1_live_matches_the_trace_and_changes_nothing(tmp_path) -> None:
    overrides = helpers.short(3.0)
    sc = load("paper_case1", overrides)
    viewed = tmp_path / "viewed"
    client = watch(viewed, ["paper_case1", *helpers.sets(overrides)], TOPICS, 90.0)
    trace = np.load(viewed / "trace.npz")
    t, x = trace["t"], trace["x"]
    n = sc.n
    # Per-agent series: the plant's true output at that very step, errors from it.
    for q, i in enumerate(sc.agent_ids):
        msgs = [body for _lt, body in client.messages[f"swarm/_view/agent/{i}"]]
        assert len(msgs) >= 10, f"agent {i}: {len(msgs)} series messages"
        for body in msgs:
            row = body["step"]
            assert abs(t[row] - body["t"]) < 1e-9
            assert body["y"][0] == x[row, q, 0]
            assert body["position"][0] == x[row, q, 0]
            y0 = sc.leader().derivatives(body["t"], [0.0] * (n + 1))[0]
            assert body["tracking_error"][0] == pytest.approx(x[row, q, 0] - y0, abs=1e-12)
            assert np.isfinite(body["consensus_error"][0]) and np.isfinite(body["u"][0])
    # The scene: every agent, slot and the leader; the agents where the trace has them.
    scenes = [body for _lt, body in client.messages["swarm/_view/scene"]]
    assert len(scenes) >= 10
    checked = 0
    for scene in scenes:
        ents = {e["id"]: e for e in scene["entities"]}
        assert {f"agent/{i}" for i in sc.agent_ids} | {"leader", "links"} <= set(ents)
        assert {f"slot/{i}" for i in sc.agent_ids} <= set(ents)
        for q, i in enumerate(sc.agent_ids):
            e = ents[f"agent/{i}"]
            meta = {kv["key"]: kv["value"] for kv in e["metadata"]}
            p = point(e["spheres"][0]["pose"]["position"])
            assert p[0] == x[int(meta["step"]), q, 0]
            checked += 1
        assert len(ents["links"]["lines"][0]["points"]) == 2 * (len(sc.edges) + len(sc.b))
    assert checked >= 40
    # Health: a row per agent, nothing lost, held or rejected in a clean run.
    health = [body for _lt, body in client.messages["swarm/_view/health"]]
    assert health and [r["id"] for r in health[-1]["agents"]] == sc.agent_ids
    last = health[-1]["agents"]
    assert all(r["rejected_messages"] == 0 and r["lost_events"] == 0 for r in last)
    assert health[-1]["viewer"]["rejected"] == 0 and health[-1]["viewer"]["errors"] == 0
    # The recorder's topics, with its schemas: the same layout on an MCAP.
    assert client.channels["swarm/plant/1/meas"]["schemaName"] == "swarm.PlantMeas"
    assert client.channels["swarm/_view/scene"]["schemaName"] == "foxglove.SceneUpdate"
    meas = [body for _lt, body in client.messages["swarm/plant/1/meas"]]
    assert meas and all(b["x"] == list(x[b["step"], 0]) for b in meas)
    assert client.messages["swarm/agent/1/health"]
    # A client connected changes nothing: bit-identical to a run without a viewer.
    plain = tmp_path / "plain"
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "paper_case1", *helpers.sets(overrides)]
        + ["--out", str(plain), "--quiet", "--no-record"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert digest(viewed) == digest(plain)
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (viewed, plain))
    for k in ("rms_tracking", "rms_consensus", "max_abs_u", "steps", "diverged"):
        assert a[k] == b[k], k


def test_quad_formation_vehicles_live_in_metres(tmp_path) -> None:
    overrides = ["sim.duration=8.0", "sim.rms_window=[4.0, 8.0]", "vehicles.direct_baseline=false"]
    sc = load("quad_formation", overrides)
    topics = ["swarm/_view/scene", *(f"swarm/_view/agent/{i}" for i in sc.agent_ids)]
    client = watch(
        tmp_path / "out",
        ["quad_formation", "--mode", "realtime", *helpers.sets(overrides)],
        topics,
        240.0,
    )
    for i in sc.agent_ids:
        off = sc.agent_spec(i).extra["offset"]
        msgs = [b for _lt, b in client.messages[f"swarm/_view/agent/{i}"]]
        flying = [b for b in msgs if b["t"] > 2.0]
        assert len(flying) >= 20, f"agent {i}: {len(flying)}"
        for b in flying:
            lead = b["y0"]
            # The leader's 5 m circle at 5 m; the slot is leader + offset; the vehicle near it.
            assert np.hypot(lead[0], lead[1]) == pytest.approx(5.0, abs=1e-9)
            assert lead[2] == pytest.approx(5.0)
            assert b["slot"] == pytest.approx([lead[a] + off[a] for a in range(3)])
            assert b["position"] == b["y"]
            assert np.linalg.norm(np.subtract(b["position"], b["slot"])) < 4.0
            assert 1.0 < b["position"][2] < 10.0
    scenes = [b for _lt, b in client.messages["swarm/_view/scene"]]
    ents = {e["id"]: e for e in scenes[-1]["entities"]}
    assert {
        "leader",
        *(f"agent/{i}" for i in sc.agent_ids),
        *(f"slot/{i}" for i in sc.agent_ids),
    } <= set(ents)
    lead = point(ents["leader"]["spheres"][0]["pose"]["position"])
    assert np.hypot(lead[0], lead[1]) == pytest.approx(5.0, abs=1e-6)


def test_bad_input_is_rejected_counted_and_shown() -> None:
    sc = load("paper_case1")
    model = ViewModel(sc, "swarm")
    good = encode_meas(1, 1, 0.001, 1, [0.1, 0.0, 0.0])
    for i in sc.agent_ids:
        model.offer(keys.plant_meas("swarm", i), encode_meas(i, 1, 0.001, 1, [0.1, 0.0, 0.0]))
    model.offer(keys.agent_state("swarm", 2), b"\xc1garbage")
    model.offer(keys.agent_state("swarm", 3), encode_state(4, 1, 0.0, 0, [0.0] * 3, [0.0]))
    model.offer(keys.plant_meas("swarm", 1), good[:-3])  # truncated: found at the frame
    model.offer(keys.agent_health("swarm", 1), b"\x93\x01\x02\x03")
    model.offer("swarm/agent/x/state", good)  # not a message key
    frame = model.frame()
    assert frame is not None and set(frame["agents"]) == set(sc.agent_ids)
    assert model.rejected == 4 and model.other == 1
    reasons = [r["reason"] for r in model.rejected_out]
    assert len(reasons) == 4 and "sender_mismatch" in reasons and "malformed" in reasons
    rows = model.health_rows(frame)
    assert [r["id"] for r in rows] == sc.agent_ids


def test_layout_loads_with_foxglove_panel_types_and_docs_say_how_to_open_it() -> None:
    import foxglove.layouts as fl

    layout = json.loads(LAYOUT_PATH.read_text())
    assert layout == json.loads(build_layout())  # the shipped file is what the code makes
    known = set()
    for _name, cls in inspect.getmembers(fl, inspect.isclass):
        if issubclass(cls, fl.BasePanel) and cls is not fl.BasePanel:
            src = inspect.getsource(cls)
            if '"panelType": "' in src:
                known.add(src.split('"panelType": "')[1].split('"')[0])
    found: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            if node.get("type") == "panel":
                found.append(node["panelType"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(layout["content"])
    assert {"ThreeDee", "Plot", "Table", "Log"} <= set(found) and set(found) <= known
    docs = (REPO / "docs" / "viewer.md").read_text()
    assert "tools/foxglove_layout.json" in docs and "ws://127.0.0.1:8765" in docs
    assert "run.mcap" in docs
