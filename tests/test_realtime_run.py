"""Realtime fast path (tools/fastpath.py) and `swarm run --mode realtime` over real processes.

The default tests check mechanics and structure only; the issue 3/4 acceptance numbers
(overrun fractions, rms at 1 kHz, 15 s) depend on the machine and are @slow.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from bus import keys
from bus.transport import Bus, make_config
from sitl.scenario import load
from tests.helpers import WAIT, free_endpoint, sets, skip_without_fifo, swarm_run, wait_done
from tools.cli import build_parser
from tools.fastpath import RING_CAPACITY, PolledInbox, decimation_entries
from tools.run import Launcher


def take_until(inbox: PolledInbox, count: int) -> list[tuple[str, int, bytes]]:
    got: list[tuple[str, int, bytes]] = []
    deadline = time.monotonic() + WAIT
    while len(got) < count and time.monotonic() < deadline:
        got += inbox.take(timeout=0.05)
    return got


def warm_up(pub: object, inbox: PolledInbox, probe: bytes) -> None:
    """Put ``probe`` until it comes out of ``inbox``: the subscription reached the publisher."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        pub.put(probe)  # type: ignore[attr-defined]
        if any(p == probe for _k, _i, p in inbox.take(timeout=0.05)):
            inbox.take()
            return
    raise AssertionError("subscription never became ready")


@pytest.fixture
def two_buses():
    entry = free_endpoint()
    with Bus(make_config(listen=[entry])) as a, Bus(make_config(connect=[entry])) as b:
        yield a, b


def test_polled_inbox_hands_over_every_sample_in_order_per_key(two_buses):
    sender, receiver = two_buses
    inbox = PolledInbox()
    inbox.add(receiver, keys.agent_state("swarm", 2), "state", 2)
    inbox.add(receiver, keys.plant_meas("swarm", 1), "meas", 1)
    # Blocking publishers: a loaded machine must not drop before the ring (that is not tested).
    pub_state = sender.publisher(keys.agent_state("swarm", 2), latest_value=False)
    pub_meas = sender.publisher(keys.plant_meas("swarm", 1), latest_value=False)
    warm_up(pub_state, inbox, b"probe-state")
    warm_up(pub_meas, inbox, b"probe-meas")
    for k in range(50):
        pub_state.put(b"s%d" % k)
        pub_meas.put(b"m%d" % k)
    got = take_until(inbox, 100)
    assert [p for kind, i, p in got if (kind, i) == ("state", 2)] == [b"s%d" % k for k in range(50)]
    assert [p for kind, i, p in got if (kind, i) == ("meas", 1)] == [b"m%d" % k for k in range(50)]
    assert len(got) == 100 and inbox.dropped == 0
    assert inbox.take() == []


def sync(pub: object, inbox: PolledInbox, token: bytes) -> None:
    """Put ``token`` and wait for it: everything sent before it on the same link has arrived."""
    pub.put(token)  # type: ignore[attr-defined]
    assert token in [p for _k, _i, p in take_until_payload(inbox, token)]


def take_until_payload(inbox: PolledInbox, payload: bytes) -> list[tuple[str, int, bytes]]:
    got: list[tuple[str, int, bytes]] = []
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline and not any(p == payload for _k, _i, p in got):
        got += inbox.take(timeout=0.05)
    return got


def test_a_full_ring_keeps_the_newest_and_counts_a_drop(two_buses):
    sender, receiver = two_buses
    inbox = PolledInbox(capacity=8)
    inbox.add(receiver, keys.agent_state("swarm", 3), "state", 3)
    marks = PolledInbox()  # a second key on the same link: arrival order is kept across keys
    marks.add(receiver, keys.agent_state("swarm", 4), "state", 4)
    # Blocking, batched publishers: nothing is dropped before the ring.
    pub = sender.publisher(keys.agent_state("swarm", 3), latest_value=False)
    pub_mark = sender.publisher(keys.agent_state("swarm", 4), latest_value=False)
    warm_up(pub, inbox, b"probe")
    warm_up(pub_mark, marks, b"probe")
    sync(pub_mark, marks, b"mark-0")
    inbox.take()
    for k in range(40):
        pub.put(b"%d" % k)
    sync(pub_mark, marks, b"mark-1")  # all 40 are in (or through) the ring now
    got = [p for _k, _i, p in inbox.take()]
    assert got == [b"%d" % k for k in range(32, 40)]  # the newest 8, in order
    assert inbox.dropped == 1  # the full ring is visible
    assert inbox.take() == []


def test_put_items_come_out_of_take_and_the_limit_counts_drops():
    inbox = PolledInbox(limit=2)
    for k in range(4):
        inbox.put("cmd", 1, b"%d" % k)
    assert inbox.take() == [("cmd", 1, b"0"), ("cmd", 1, b"1")]
    assert inbox.dropped == 2 and inbox.received == 2
    assert inbox.take(timeout=0.01) == []


def test_ring_capacity_must_be_positive(two_buses):
    _, receiver = two_buses
    with pytest.raises(ValueError, match="capacity"):
        receiver.subscribe_ring("swarm/agent/1/state", 0)
    assert RING_CAPACITY >= 64  # a stall of tens of periods loses nothing


def test_decimation_rules_cover_exactly_the_per_step_keys():
    assert decimation_entries("swarm", [1, 2], 0.001, 1) == {}
    (entry,) = decimation_entries("swarm", [1, 2], 0.001, 10)["downsampling"]
    assert entry["flows"] == ["ingress"] and entry["messages"] == ["put"]
    exprs = {r["key_expr"] for r in entry["rules"]}
    assert exprs == {
        "swarm/leader/ref",
        *(f"swarm/agent/{i}/state" for i in (1, 2)),
        *(f"swarm/plant/{i}/meas" for i in (1, 2)),
        *(f"swarm/plant/{i}/cmd" for i in (1, 2)),
    }
    # Kept when 9.5 periods have passed since the last kept sample: every 10th at 1 kHz.
    assert all(r["freq"] == pytest.approx(1 / 0.0095) for r in entry["rules"])


def test_a_decimating_session_drops_per_step_samples_inside_zenoh_but_keeps_health():
    entry = free_endpoint()
    extra = decimation_entries("swarm", [1], 0.001, 10)
    with (
        Bus(make_config(listen=[entry])) as sender,
        Bus(make_config(connect=[entry], extra=extra)) as receiver,
    ):
        inbox = PolledInbox(capacity=1000)
        inbox.add(receiver, keys.agent_state("swarm", 1), "state", 1)
        inbox.add(receiver, keys.agent_health("swarm", 1), "health", 1)
        pub_state = sender.publisher(keys.agent_state("swarm", 1), latest_value=False)
        pub_health = sender.publisher(keys.agent_health("swarm", 1), latest_value=False)
        warm_up(pub_health, inbox, b"probe")
        for k in range(200):  # at the swarm's own pace, 1 kHz (an unpaced burst can overrun
            pub_state.put(b"s%d" % k)  # the receive path and drop a message, decimation or not)
            pub_health.put(b"h%d" % k)
            time.sleep(0.001)
        got = take_until_payload(inbox, b"h199")  # same link: every state before it is in
        health = [p for kind, _i, p in got if kind == "health"]
        states = [p for kind, _i, p in got if kind == "state"]
        assert health == [b"h%d" % k for k in range(200)]
        # 200 states in ~200-300 ms, one kept per 9.5 ms: most never reach Python.
        assert 1 <= len(states) < 100
        assert states[0] == b"s0"


# -- the swarm -----------------------------------------------------------------------------


def swarm_run_realtime(
    out: Path, duration: float, *argv: str, window: tuple[float, float] | None = None
) -> dict:
    t0, t1 = window if window is not None else (duration / 2, duration)
    overrides = [f"sim.duration={duration}", f"sim.rms_window=[{t0}, {t1}]"]
    proc = swarm_run(
        out, "--mode", "realtime", "--listen", free_endpoint(), "--quiet", *argv, *sets(overrides)
    )
    _, err = wait_done(proc, timeout=WAIT + duration)
    assert proc.returncode == 0, err
    return json.loads((out / "metrics.json").read_text())


def test_a_short_realtime_run_converges_with_a_decimated_recording(tmp_path):
    skip_without_fifo()
    # dt = 2 ms (as tests/test_run.py): the same mechanics with room on 2 shared cores; the
    # 1 kHz acceptance is @slow below.
    got = swarm_run_realtime(tmp_path, 4.0, "--set", "sim.dt=0.002", window=(3.0, 4.0))
    assert got["mode"] == "realtime" and got["steps"] == 2000
    assert got["diverged"] is False
    # No rms bound here: at realtime it depends on how loaded the shared cores are (a late
    # sample now and then); the tracking targets are the @slow acceptance tests below.
    assert all(r is not None for r in got["rms_tracking"])
    for key in ("overruns", "loop_jitter_us_p99", "rejected_messages"):
        assert len(got[key]) == 4 and all(v is not None for v in got[key]), key
    assert got["rejected_messages"] == [0, 0, 0, 0]
    for i in got["agents"]:
        counters = got["per_agent"][str(i)]
        assert counters["inbox_dropped"] == 0
        # Steps that sensed an older meas (the plant's of step k was not in yet).
        assert 0 <= counters.get("meas_late_steps", 0) <= counters["loop_steps"]
    # The recorder ran at 1/10 of the per-step traffic; metrics came from the plant's trace.
    assert got["recorded"] is True and got["record_decimate"] == 10
    record = json.loads((tmp_path / "record.json").read_text())
    assert record["decimate"] == 10
    published_states = 4 * 2000
    assert 0 < record["by_kind"]["state"] < published_states / 2
    assert record["by_kind"]["health"] > 0
    cpu = {(p["role"], p["id"]): p["cpu_s"] for p in got["processes"]}
    hosted = [i for p in got["processes"] if p["role"] == "agent" for i in p["agents"]]
    assert sorted(hosted) == got["agents"]  # every agent in exactly one process
    assert {r for r in cpu if r[0] != "agent"} == {("recorder", 0), ("plant", 0), ("leader", 0)}
    assert all(v is not None and v > 0 for v in cpu.values())


@pytest.mark.parametrize(
    ("argv", "want"),
    [(["--mode", "realtime"], 10), ([], 1), (["--mode", "realtime", "--record-decimate", "1"], 1)],
)
def test_the_recorder_decimates_by_default_only_in_realtime(tmp_path, argv, want):
    args = build_parser().parse_args(["run", "paper_case1", "--out", str(tmp_path), *argv])
    launcher = Launcher(load("paper_case1"), args)
    assert launcher.record_decimate() == want
    launcher.recorder = True
    launcher.listen = "tcp/127.0.0.1:7447"
    launcher.build_parts()
    (rec,) = [p for p in launcher.parts if p.role == "recorder"]
    assert rec.argv[rec.argv.index("--decimate") + 1] == str(want)


# -- acceptance (issues 3 and 4): machine-dependent, so @slow ------------------------------


@pytest.mark.slow
def test_issue3_paper_case1_realtime_at_1khz(tmp_path):
    skip_without_fifo()
    got = swarm_run_realtime(tmp_path, 15.0, window=(10.0, 15.0))
    assert got["diverged"] is False
    assert got["worst_rms_tracking"] <= 5e-2
    for i, overruns in zip(got["agents"], got["overruns"], strict=True):
        steps = got["per_agent"][str(i)]["loop_steps"]
        assert overruns <= 0.01 * steps, f"agent {i}: {overruns} overruns in {steps} steps"


@pytest.mark.slow
def test_issue4_paper_case1_realtime_with_5ms_latency(tmp_path):
    skip_without_fifo()
    got = swarm_run_realtime(tmp_path, 15.0, "--latency", "5ms", window=(10.0, 15.0))
    assert got["diverged"] is False
    assert got["worst_rms_tracking"] <= 2e-3
