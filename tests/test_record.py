"""tools.record: MCAP recording over real Zenoh on loopback, rejection counting, read-back.

Run as a script (``python tests/test_record.py publish ...``) this file is the
publisher process the tests record from.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # when run as the publisher script
    sys.path.insert(0, str(REPO))

from bus import keys  # noqa: E402
from bus.codec import encode_cmd, encode_health, encode_meas, encode_ref, encode_state  # noqa: E402
from tests.helpers import WAIT, free_endpoint, swarm, wait_done, wait_until  # noqa: E402
from tools.record import (  # noqa: E402
    LIVELINESS_TOPIC,
    REJECTED_TOPIC,
    Recorder,
    iter_recording,
    load_recording,
    message_schemas,
    read_recording,
)

NS = "rectest"
N_DIM, M_DIM = 3, 1


# -- what the publisher process sends ------------------------------------------------------


def valid_messages(ns: str, steps: int = 20) -> list[tuple[str, bytes, dict]]:
    """(key, payload, the JSON the recorder must write) for every message kind."""
    out = []
    for k in range(steps):
        t = 0.001 * k
        y = [2.0 * math.sin(2 * t), 4.0 * math.cos(2 * t), -8.0 * math.sin(2 * t), 1.5]
        out.append(
            (
                keys.leader_ref(ns),
                encode_ref(k + 1, t, k, y),
                {"sender": 0, "seq": k + 1, "stamp": t, "step": k, "y": y},
            )
        )
        for i in (1, 2):
            x = [0.1 * i + t, 0.2, -0.3 * k]
            out.append(
                (
                    keys.plant_meas(ns, i),
                    encode_meas(i, k + 1, t, k, x),
                    {"sender": i, "seq": k + 1, "stamp": t, "step": k, "x": x},
                )
            )
            xh = [v + 1e-3 for v in x]
            out.append(
                (
                    keys.agent_state(ns, i),
                    encode_state(i, k + 1, t, k, xh, [0.5 * i]),
                    {"sender": i, "seq": k + 1, "stamp": t, "step": k, "x": xh, "nu": [0.5 * i]},
                )
            )
            out.append(
                (
                    keys.plant_cmd(ns, i),
                    encode_cmd(i, k + 1, t, k, [1.25 * k]),
                    {"sender": i, "seq": k + 1, "stamp": t, "step": k, "u": [1.25 * k]},
                )
            )
    counters = {"rejected_messages": 3, "loop_overruns": 0, "cpu": 0.25}
    out.append(
        (
            keys.agent_health(ns, 1),
            encode_health(1, 7, 0.5, "agent", counters, 500),
            {
                "sender": 1,
                "seq": 7,
                "stamp": 0.5,
                "step": 500,
                "role": "agent",
                "counters": counters,
            },
        )
    )
    return out


def garbage_messages(ns: str) -> list[tuple[str, bytes, str]]:
    """(key, payload, the reason the decoder must give)."""
    nan_meas = msgpack.packb([1, "meas", 1, 5, 0.1, 5, [0.0, float("nan"), 0.0]])
    return [
        (keys.agent_state(ns, 1), b"\xc1not msgpack", "malformed"),
        (keys.plant_meas(ns, 2), encode_meas(1, 9, 0.1, 9, [0.0, 0.0, 0.0]), "sender_mismatch"),
        (keys.plant_meas(ns, 1), nan_meas, "non_finite"),
        (keys.plant_cmd(ns, 1), encode_cmd(1, 9, 0.1, 9, [0.0, 1.0]), "length"),
        (keys.leader_ref(ns), msgpack.packb([2, "ref", 0, 1, 0.0, 0, [0.0] * 4]), "version"),
        (f"{ns}/something/else", b"hello", "key"),
    ]


def trace_messages(ns: str, trace_path: str) -> list[tuple[str, bytes]]:
    """The messages a lockstep plant, leader and agents publish for a saved Trace."""
    from sitl.simulator import Trace

    tr = Trace.load(trace_path)
    out = []
    last = tr.steps_done
    for k in range(last + 1):
        t = float(tr.t[k])
        out.append((keys.leader_ref(ns), encode_ref(k + 1, t, k, tr.y0[k])))
        for q, i in enumerate(tr.ids):
            out.append((keys.plant_meas(ns, i), encode_meas(i, k + 1, t, k, tr.x[k, q])))
            if k < last:  # no step after the last sample: nothing to sense or act on
                out.append(
                    (
                        keys.agent_state(ns, i),
                        encode_state(i, k + 1, t, k, tr.x_hat[k, q], [0.0] * tr.m),
                    )
                )
                out.append((keys.plant_cmd(ns, i), encode_cmd(i, k + 1, t, k, tr.u[k, q])))
    return out


def publisher_main(argv: list[str]) -> int:
    """A separate process: join, wait for the recorder, publish, report the count on stdout."""
    from bus.transport import Bus, make_config

    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--ns", required=True)
    p.add_argument("--what", choices=("fixture", "trace"), default="fixture")
    p.add_argument("--trace", default=None)
    p.add_argument("--plant-token", action="store_true")
    p.add_argument("--hold", type=float, default=0.3, help="keep the session this long after")
    args = p.parse_args(argv)
    import zenoh

    if args.what == "fixture":
        msgs = [(k, b) for k, b, _ in valid_messages(args.ns)]
        msgs += [(k, b) for k, b, _ in garbage_messages(args.ns)]
    else:
        msgs = trace_messages(args.ns, args.trace)
    with Bus(make_config(connect=[args.connect]), ns=args.ns) as bus:
        if args.plant_token:
            bus.declare_liveliness("plant", 0)
        watcher = bus.watch_liveliness()
        if not watcher.wait_alive("recorder", 0, WAIT):
            print("no recorder", flush=True)
            return 3
        publishers = {}
        for key, _ in msgs:
            if key not in publishers:
                # BLOCK: every sample counts here (the swarm's own 1 kHz publishers drop).
                publishers[key] = bus.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK
                )
        for pub in publishers.values():
            if not wait_until(lambda pub=pub: pub.matching_status.matching):
                print("no subscriber", flush=True)
                return 4
        for key, payload in msgs:
            publishers[key].put(payload)
        print(f"sent {len(msgs)}", flush=True)
        time.sleep(args.hold)
        for pub in publishers.values():
            pub.undeclare()
    return 0


def spawn_publisher(endpoint: str, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "publish", "--connect", endpoint, *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def read_mcap(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, schema, ch, msg) for schema, ch, msg in reader.iter_messages()]
        metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return summary, messages, metadata


# -- recording over Zenoh -----------------------------------------------------------------


def test_recorder_writes_a_channel_per_key_with_schemas_from_a_zenoh_publisher(tmp_path):
    from bus.transport import Bus, make_config

    endpoint = free_endpoint()
    path = tmp_path / "run.mcap"
    valid = valid_messages(NS)
    garbage = garbage_messages(NS)
    with Bus(make_config(listen=[endpoint]), ns=NS) as bus:
        rec = Recorder(bus, path, NS, N_DIM, M_DIM)
        bus.declare_liveliness("recorder", 0)
        proc = spawn_publisher(endpoint, "--ns", NS)
        try:
            out, err = proc.communicate(timeout=WAIT * 2)
        finally:
            proc.kill()
        assert proc.returncode == 0, (out, err)
        assert out.strip() == f"sent {len(valid) + len(garbage)}"
        assert rec.wait_written(len(valid) + len(garbage), WAIT), rec.counters()
        counters = rec.close()
    assert counters["written"] == len(valid)
    assert counters["rejected"] == len(garbage)
    assert counters["overflow"] == 0 and counters["write_errors"] == 0

    summary, messages, metadata = read_mcap(path)
    assert summary is not None and summary.statistics.message_count >= len(valid) + len(garbage)
    by_topic: dict[str, list] = {}
    for topic, schema, ch, msg in messages:
        by_topic.setdefault(topic, []).append((schema, ch, msg))
    expected_topics = {k for k, _, _ in valid} | {f"{NS}/{REJECTED_TOPIC}"}
    assert expected_topics <= set(by_topic)
    assert set(by_topic) - expected_topics <= {f"{NS}/{LIVELINESS_TOPIC}"}
    for topic in {k for k, _, _ in valid}:
        schema, ch, _ = by_topic[topic][0]
        assert ch.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        js = json.loads(schema.data)
        assert js["type"] == "object"
        assert set(js["required"]) == set(json.loads(by_topic[topic][0][2].data))
    # Every message decodes to exactly what was sent, in order per key.
    sent_by_topic: dict[str, list[dict]] = {}
    for key, _, body in valid:
        sent_by_topic.setdefault(key, []).append(body)
    for topic, sent in sent_by_topic.items():
        got = [json.loads(msg.data) for _, _, msg in by_topic[topic]]
        assert got == sent, topic
        stamps = [msg.publish_time for _, _, msg in by_topic[topic]]
        assert stamps == [int(b["stamp"] * 1e9) for b in sent]
        assert all(msg.log_time > 0 for _, _, msg in by_topic[topic])
    # Garbage: counted by reason, kept raw on the rejected channel.
    rejected = [json.loads(msg.data) for _, _, msg in by_topic[f"{NS}/{REJECTED_TOPIC}"]]
    assert sorted(r["reason"] for r in rejected) == sorted(r for _, _, r in garbage)
    raw = {(r["key"], base64.b64decode(r["payload_base64"])) for r in rejected}
    assert raw == {(k, b) for k, b, _ in garbage}
    for _, _, reason in garbage:
        assert counters["rejected_by_reason"][reason] >= 1
    meta = metadata["swarm.recording"]
    assert meta["ns"] == NS and json.loads(meta["n"]) == N_DIM


def test_swarm_record_stops_when_the_plant_leaves_and_reads_back_as_a_trace(tmp_path):
    from sitl.scenario import load

    sc = load("paper_case1", ["sim.duration=0.05", "sim.rms_window=[0, 0.05]"])
    trace_dir = tmp_path / "sim"
    trace = synthetic_trace(sc, steps=50)
    trace_dir.mkdir()
    trace.save(str(trace_dir / "trace.npz"))
    endpoint = free_endpoint()
    out = tmp_path / "rec"
    recorder = swarm("record", "paper_case1", "--out", str(out), "--listen", endpoint, "--ns", NS)
    try:
        pub = spawn_publisher(
            endpoint,
            "--ns",
            NS,
            "--what",
            "trace",
            "--trace",
            str(trace_dir / "trace.npz"),
            "--plant-token",
            "--hold",
            "0.5",
        )
        pub_out, pub_err = pub.communicate(timeout=WAIT * 2)
        assert pub.returncode == 0, (pub_out, pub_err)
        rec_out, rec_err = recorder.communicate(timeout=WAIT)
    finally:
        recorder.kill()
        pub.kill()
    assert recorder.returncode == 0, rec_err
    summary = json.loads((out / "record.json").read_text())
    assert summary["stopped_by"] == "plant gone"
    sent = int(pub_out.split()[-1])
    assert summary["written"] == sent and summary["rejected"] == 0
    back = read_recording(out / "run.mcap", sc)
    np.testing.assert_array_equal(back.t, trace.t)
    np.testing.assert_array_equal(back.x, trace.x)
    np.testing.assert_array_equal(back.u, trace.u)


def test_swarm_record_flushes_a_valid_file_on_sigterm(tmp_path):
    import signal

    out = tmp_path / "rec"
    recorder = swarm("record", "paper_case1", "--out", str(out), "--ns", NS)
    try:
        # The file exists once the recorder runs (its signal handlers are installed first).
        assert wait_until(lambda: (out / "run.mcap").exists()), recorder.stderr
        recorder.send_signal(signal.SIGTERM)
        _, err = recorder.communicate(timeout=WAIT)
    finally:
        recorder.kill()
    assert recorder.returncode == 0, err
    assert json.loads((out / "record.json").read_text())["stopped_by"] == "SIGTERM"
    summary, _, metadata = read_mcap(out / "run.mcap")  # has its summary: finished cleanly
    assert summary is not None and json.loads(metadata["swarm.recording"]["overrides"]) == []


def test_swarm_record_secure_is_a_client_of_the_hub_with_its_own_certificate(tmp_path):
    no_certs = tmp_path / "certs"
    no_certs.mkdir()
    (no_certs / "ca.pem").write_text("")  # a CA but not the recorder's certificate
    base = ["record", "paper_case1", "--out", str(tmp_path / "rec"), "--secure", str(no_certs)]
    _, err = wait_done(proc := swarm(*base, "--connect", free_endpoint("tls")))
    assert proc.returncode == 2 and "recorder.pem not found" in err
    _, err = wait_done(proc := swarm(*base, "--listen", free_endpoint("tls")))
    assert proc.returncode == 2 and "drop --listen" in err
    assert not (tmp_path / "rec" / "run.mcap").exists()


# -- without a network: offer() directly -----------------------------------------------------


def synthetic_trace(sc, steps: int, seed: int = 1):
    """A Trace with distinct pseudo-random values everywhere a recording can carry them."""
    from sitl.simulator import Trace

    rng = np.random.default_rng(seed)
    N, n, m = len(sc.agent_ids), sc.n, sc.m
    T = steps + 1
    u = rng.normal(size=(T, N, m))
    u[-1] = 0.0  # the last sample has no command after it
    x_hat = rng.normal(size=(T, N, m * n))
    x_hat[-1] = np.nan
    return Trace(
        ids=list(sc.agent_ids),
        t=np.arange(T) * sc.dt,
        x=rng.normal(size=(T, N, m * n)),
        x_hat=x_hat,
        y0=rng.normal(size=(T, m * (n + 1))),
        u=u,
        d=np.full((T, N, m), np.nan),
        d_hat=np.full((T, N, m), np.nan),
        n=n,
        m=m,
        steps_done=steps,
    )


def test_read_recording_round_trip_in_lockstep(tmp_path):
    from sitl.scenario import load
    from sitl.simulator import Trace

    sc = load("paper_case1")
    trace = synthetic_trace(sc, steps=200)
    trace_path = tmp_path / "trace.npz"
    trace.save(str(trace_path))
    rng = random.Random(3)
    msgs = trace_messages(NS, str(trace_path))
    # Arrival order across keys is not the publication order on a real bus.
    rng.shuffle(msgs)
    path = tmp_path / "run.mcap"
    with Recorder(None, path, NS, sc.n, sc.m) as rec:
        for key, payload in msgs:
            rec.offer(key, payload)
    assert rec.counters()["written"] == len(msgs)
    got = load_recording(path, sc)
    assert got.align == "step"
    back = got.trace
    assert isinstance(back, Trace) and back.ids == trace.ids and (back.n, back.m) == (3, 1)
    assert back.steps_done == trace.steps_done
    for name in ("t", "x", "x_hat", "y0", "u"):
        np.testing.assert_array_equal(getattr(back, name), getattr(trace, name), err_msg=name)
    assert np.isnan(back.d).all() and np.isnan(back.d_hat).all()
    assert got.missing == {"x": 0, "x_hat": len(trace.ids), "u": len(trace.ids), "y0": 0}


def test_read_recording_realtime_takes_the_latest_sample_at_or_before_each_plant_sample(tmp_path):
    from sitl.scenario import load

    sc = load("paper_case1")
    path = tmp_path / "run.mcap"
    dt = 0.01
    plant_t = [1.0 + dt * k for k in range(10)]
    # Agents run their own clocks: their own steps, stamps between the plant's.
    agent_t = [1.0 + 0.004 + 0.007 * j for j in range(12)]
    with Recorder(None, path, NS, sc.n, sc.m) as rec:
        for k, t in enumerate(plant_t):
            for i in sc.agent_ids:
                rec.offer(keys.plant_meas(NS, i), encode_meas(i, k + 1, t, k + 100, [t, i, 0.0]))
        for j, t in enumerate(agent_t):
            for i in sc.agent_ids:
                rec.offer(keys.agent_state(NS, i), encode_state(i, j + 1, t, j, [j, i, t], [-j]))
                rec.offer(keys.plant_cmd(NS, i), encode_cmd(i, j + 1, t, j, [10.0 * j + i]))
            rec.offer(keys.leader_ref(NS), encode_ref(j + 1, t, j, [j, 0.0, 0.0, t]))
    got = load_recording(path, sc)
    assert got.align == "stamp"
    tr = got.trace
    np.testing.assert_array_equal(tr.t, plant_t)
    for r, t in enumerate(plant_t):
        before = [j for j, ta in enumerate(agent_t) if ta <= t]
        if not before:
            assert np.isnan(tr.x_hat[r]).all() and np.isnan(tr.y0[r]).all()
            assert (tr.u[r] == 0.0).all()  # no command yet: the plant holds zero
            continue
        j = before[-1]
        for q, i in enumerate(sc.agent_ids):
            assert tr.x_hat[r, q].tolist() == [j, i, agent_t[j]]
            assert got.nu[r, q].tolist() == [-j]
            assert tr.u[r, q].tolist() == [10.0 * j + i]
        assert tr.y0[r].tolist() == [j, 0.0, 0.0, agent_t[j]]
    assert tr.x[:, 1, 1].tolist() == [2.0] * len(plant_t)


def test_garbage_is_counted_and_never_stops_the_recording(tmp_path):
    rng = random.Random(7)
    path = tmp_path / "run.mcap"
    good = valid_messages(NS, steps=3)
    garbage_keys = [k for k, _, _ in good] + [
        f"{NS}/x",
        f"{NS}/agent/0/state",
        f"{NS}/agent/01/cmd",
    ]
    junk = []
    for _ in range(500):
        key = rng.choice(garbage_keys)
        size = rng.randrange(0, 64)
        junk.append((key, bytes(rng.randrange(256) for _ in range(size))))
    # A valid payload on the wrong kind of key, and every mutation of one valid payload.
    junk.append((keys.plant_cmd(NS, 1), good[1][1]))
    base = good[1][1]
    for pos in range(len(base)):
        mutated = bytearray(base)
        mutated[pos] ^= 0xFF
        junk.append((good[1][0], bytes(mutated)))
    with Recorder(None, path, NS, N_DIM, M_DIM) as rec:
        for key, payload in junk:
            rec.offer(key, payload)
        for key, payload, _ in good:
            rec.offer(key, payload)
    c = rec.counters()
    assert c["write_errors"] == 0
    assert c["written"] + c["rejected"] == len(junk) + len(good)
    assert c["rejected"] >= 500  # random bytes essentially never form a valid message
    assert c["written"] >= len(good)
    rows = list(iter_recording(path))
    assert sum(1 for topic, _, _ in rows if topic.endswith(REJECTED_TOPIC)) == c["rejected"]
    assert sum(1 for topic, _, _ in rows if not topic.endswith(REJECTED_TOPIC)) == c["written"]


def test_backlog_limit_drops_and_counts_instead_of_growing(tmp_path):
    with Recorder(None, tmp_path / "run.mcap", NS, N_DIM, M_DIM, max_backlog=0) as rec:
        for key, payload, _ in valid_messages(NS, steps=2):
            rec.offer(key, payload)
    c = rec.counters()
    assert c["overflow"] == len(valid_messages(NS, steps=2)) and c["written"] == 0


def test_close_is_thread_safe_and_idempotent(tmp_path):
    path = tmp_path / "run.mcap"
    rec = Recorder(None, path, NS, N_DIM, M_DIM)
    msgs = valid_messages(NS, steps=50)
    for key, payload, _ in msgs:
        rec.offer(key, payload)
    results: list[dict] = []
    threads = [threading.Thread(target=lambda: results.append(rec.close())) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(results) == 4 and all(r["written"] == len(msgs) for r in results)
    rec.offer(*msgs[0][:2])  # after close: dropped and counted, not written
    assert rec.counters()["late"] == 1
    summary, messages, _ = read_mcap(path)
    assert len([m for m in messages if not m[0].endswith(LIVELINESS_TOPIC)]) == len(msgs)


def test_a_truncated_recording_is_read_up_to_the_damage(tmp_path):
    path = tmp_path / "run.mcap"
    msgs = valid_messages(NS, steps=400)
    with Recorder(None, path, NS, N_DIM, M_DIM, chunk_size=4096) as rec:
        for key, payload, _ in msgs:
            rec.offer(key, payload)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a writer killed mid-run: no summary, half a chunk
    rows = list(iter_recording(cut))
    assert 0 < len(rows) < len(msgs)
    sent = {(k, json.dumps(b, sort_keys=True)) for k, _, b in msgs}
    assert all((topic, json.dumps(body, sort_keys=True)) in sent for topic, _, body in rows)


def test_schemas_describe_every_field_the_recorder_writes():
    schemas = message_schemas(3, 2)
    for kind, (name, js) in schemas.items():
        assert name.startswith("swarm.") and js["additionalProperties"] is False
        assert {"sender", "seq", "stamp", "step"} <= set(js["properties"]), kind
    assert schemas["state"][1]["properties"]["x"]["minItems"] == 6
    assert schemas["state"][1]["properties"]["nu"]["maxItems"] == 2
    assert schemas["ref"][1]["properties"]["y"]["minItems"] == 8
    assert schemas["cmd"][1]["properties"]["u"]["minItems"] == 2


def test_read_recording_rejects_a_file_without_plant_measurements(tmp_path):
    from sitl.scenario import load

    path = tmp_path / "run.mcap"
    with Recorder(None, path, NS, 3, 1) as rec:
        rec.offer(keys.leader_ref(NS), encode_ref(1, 0.0, 0, [0.0] * 4))
    with pytest.raises(ValueError, match="no plant measurements"):
        read_recording(path, load("paper_case1"))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "publish":
        sys.exit(publisher_main(sys.argv[2:]))
    sys.exit(2)
