"""Hostile input, property-based: every decoder, an in-process agent and real agent processes.

Nothing raises out of a loop, every bad message is counted (exactly, where the test sees
every message arrive), and the swarm's numbers do not change.
"""

from __future__ import annotations

import json
import math
import time

from hypothesis import given, settings
from hypothesis import strategies as st

from bus import keys
from bus.agent_node import CheckedDecoder
from bus.codec import (
    MAX_ABS,
    Decoder,
    encode_meas,
    encode_ref,
    encode_state,
)
from bus.transport import Bus, make_config
from sitl.models import paper_agent
from sitl.scenario import load
from sitl.simulator import InProcessSimulator
from tests.helpers import (
    WAIT,
    assert_same_numbers,
    free_endpoint,
    reaped,
    sets,
    skip_without_fifo,
    swarm_run,
    wait_done,
    wait_for_agents,
)

N, M = 3, 1
KINDS = ("state", "ref", "meas")
DEFECTS = ("nan", "inf", "huge", "length", "sender", "replay", "future")


# -- strategies ---------------------------------------------------------------------------------


@st.composite
def hostile(draw: st.DrawFn, kind: str | None = None, sender: int = 2) -> tuple[str, str, bytes]:
    """(kind, defect, payload) of a well-typed message with one defect a receiver must catch.

    ``sender`` is the id the key names (the neighbour j of agent/j/state, the agent i of
    plant/i/meas); replays carry an old seq and step 0, futures a seq an hour or more ahead.
    """
    kind = kind or draw(st.sampled_from(KINDS))
    defect = draw(st.sampled_from(DEFECTS if kind != "ref" else DEFECTS[:4] + DEFECTS[5:]))
    length = {"state": N * M, "ref": (N + 1) * M, "meas": N * M}[kind]
    vec = draw(st.lists(st.floats(-10.0, 10.0), min_size=length, max_size=length))
    now_us = time.time_ns() // 1000
    seq = now_us + draw(st.integers(-(10**6), 0))  # an honest-looking seq
    step = draw(st.integers(1, 10**6))
    stamp = step * 0.001
    who = sender
    if defect in ("nan", "inf", "huge"):
        bad = {"nan": math.nan, "inf": draw(st.sampled_from([math.inf, -math.inf]))}.get(
            defect, draw(st.floats(MAX_ABS * 1.001, 1e300))
        )
        vec[draw(st.integers(0, length - 1))] = bad
    elif defect == "length":
        vec = vec + [0.0] * draw(st.integers(1, 3)) if draw(st.booleans()) else vec[:-1]
    elif defect == "sender":
        who = draw(st.integers(1, 50).filter(lambda j: j != sender))
    elif defect == "replay":
        seq, step, stamp = draw(st.integers(0, 1000)), 0, 0.0
    else:
        seq = now_us + draw(st.integers(3600 * 10**6, 2**62))
    if kind == "state":
        payload = encode_state(who, seq, stamp, step, vec, [draw(st.floats(-10.0, 10.0))])
    elif kind == "meas":
        payload = encode_meas(who, seq, stamp, step, vec)
    else:
        payload = encode_ref(seq, stamp, step, vec)
    return kind, defect, payload


# -- every decoder ------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_raise_and_every_rejection_is_counted(payload: bytes):
    for decoder in (Decoder(N, M), CheckedDecoder(N, M)):
        calls = (
            (decoder.parse_state_v, (payload, 2)),
            (decoder.parse_ref, (payload,)),
            (decoder.parse_meas, (payload, 2)),
            (decoder.parse_cmd, (payload, 2)),
            (decoder.decode_health, (payload, 2)),
            (decoder.decode, ("swarm/agent/2/state", payload)),
        )
        for parse, args in calls:
            before = decoder.total_rejected()
            result = parse(*args)
            assert (result is None) == (decoder.total_rejected() == before + 1)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_hostile_messages_are_rejected_by_the_decoders_with_a_reason(data: st.DataObject):
    kind, defect, payload = data.draw(hostile())
    decoder = CheckedDecoder(N, M)
    parse = {
        "state": lambda: decoder.parse_state_v(payload, 2),
        "ref": lambda: decoder.parse_ref(payload),
        "meas": lambda: decoder.parse_meas(payload, 2),
    }[kind]
    fields = parse()
    if defect == "replay":
        assert fields is not None  # only a receiver holding newer data can tell (below)
        return
    assert fields is None
    reason = {
        "nan": "non_finite",
        "inf": "non_finite",
        "huge": "range",
        "length": "length",
        "sender": "sender_mismatch",
        "future": "future_seq",
    }[defect]
    assert decoder.rejected[reason] == 1 and decoder.total_rejected() == 1


# -- an agent in-process ------------------------------------------------------------------------


def _primed_node():
    """Agent 2 of paper case 1 holding a valid sample of everything it reads."""
    from bus.agent_node import AgentNode

    sc = load("paper_case1")
    node = AgentNode(sc.make_agent(2))
    seq = time.time_ns() // 1000
    t = 0.5
    for j in (1, 3):
        node.receive_state(j, encode_state(j, seq, t, 500, [0.1, 0.0, 0.0], [0.0]), t)
    node.receive_ref(encode_ref(seq, t, 500, [0.0, 1.0, 0.0, -1.0]), t)
    assert node.receive_meas(encode_meas(2, seq, t, 500, [0.2, 0.0, 0.0]), t)
    assert node.rejected_total() == 0
    return node


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_an_agent_counts_every_hostile_message_and_keeps_its_good_data(data: st.DataObject):
    node = _primed_node()
    held = [list(s.x) for s in node.table.slots] + [list(node.leader.slot.y)]
    meas = list(node.controller.meas)
    count = data.draw(st.integers(1, 20))
    for _ in range(count):
        kind = data.draw(st.sampled_from(KINDS))
        if kind == "state":
            j = data.draw(st.sampled_from([1, 3]))
            node.receive_state(j, data.draw(hostile("state", sender=j))[2], 0.6)
        elif kind == "ref":
            node.receive_ref(data.draw(hostile("ref"))[2], 0.6)
        else:
            node.receive_meas(data.draw(hostile("meas", sender=2))[2], 0.6)
    node.deliver(0.6)
    assert node.rejected_total() == count  # one count per message, none missed
    assert [list(s.x) for s in node.table.slots] + [list(node.leader.slot.y)] == held
    assert list(node.controller.meas) == meas
    node.sense(0.6, 600)
    u = node.act(0.6, 600)
    assert all(math.isfinite(v) for v in Decoder(N, M).decode_cmd(u, 2).u)


# -- real agent processes -----------------------------------------------------------------------

TARGET = 2  # agent 2 reads plant/2/meas, agent/1/state, agent/3/state and leader/ref
TARGET_KEYS = {
    "meas": [keys.plant_meas("swarm", TARGET)],
    "state": [keys.agent_state("swarm", 1), keys.agent_state("swarm", 3)],
    "ref": [keys.leader_ref("swarm")],
}


def test_hostile_messages_at_a_running_lockstep_agent_are_counted_and_change_nothing(tmp_path):
    entry = free_endpoint()
    overrides = ["sim.duration=2.0", "sim.rms_window=[1.0, 2.0]"]
    # One process per agent: agent 2 hears its neighbours 1 and 3 over the bus, where the
    # hostile states are put. (Co-hosted, their states would come in memory and what is
    # forged on their keys would never reach it: tests/test_run.py's malformed-input test.)
    layout = ("--agents-per-process", "1")
    proc = swarm_run(
        tmp_path, "--listen", entry, "--no-record", "--quiet", *layout, *sets(overrides)
    )
    sent: dict[str, int] = dict.fromkeys(KINDS, 0)
    defects: set[str] = set()
    with reaped(proc):
        # Past the first steps: a replay of step 0 is then an old message, not the present.
        wait_for_agents(entry, min_step=10)
        with Bus(make_config(connect=[entry])) as bus:
            pubs = {k: [bus.publisher(key, latest_value=False) for key in v] for k, v in
                    TARGET_KEYS.items()}  # fmt: skip

            @settings(max_examples=40, deadline=None, database=None)
            @given(st.data())
            def publish(data: st.DataObject) -> None:
                for q, pub in enumerate(pubs["state"]):
                    _, defect, payload = data.draw(hostile("state", sender=(1, 3)[q]))
                    pub.put(payload)
                    sent["state"] += 1
                    defects.add(defect)
                for kind in ("meas", "ref"):
                    _, defect, payload = data.draw(hostile(kind, sender=TARGET))
                    pubs[kind][0].put(payload)
                    sent[kind] += 1
                    defects.add(defect)

            publish()
        _, err = wait_done(proc)
    assert proc.returncode == 0, err
    assert defects == set(DEFECTS)
    got = json.loads((tmp_path / "metrics.json").read_text())
    counters = got["per_agent"][str(TARGET)]
    total = sum(sent.values())
    # Every message that reached agent 2 is counted, by reason; nothing else is.
    reasons = {
        k: v for k, v in counters.items() if k.startswith("rejected_") and k != "rejected_messages"
    }
    assert sum(reasons.values()) == counters["rejected_messages"] - counters["unexpected_step"]
    assert 0 < counters["rejected_messages"] <= total
    # Each kind of defect sent shows up under its reason (for whichever keys it was drawn).
    by_defect = {
        "nan": ("non_finite",),
        "inf": ("non_finite",),
        "huge": ("range",),
        "length": ("length",),
        "sender": ("sender_mismatch",),
        "replay": ("stale_seq", "stale"),
        "future": ("future_seq",),
    }
    for defect in defects:
        names = [f"rejected_{p}{r}" for r in by_defect[defect] for p in ("", "leader_", "meas_")]
        assert sum(counters.get(n, 0) for n in names) > 0, (defect, reasons)
    # ... and the swarm's numbers are exactly those of the in-process simulator.
    assert_same_numbers(got, InProcessSimulator(load("paper_case1", overrides)).run().metrics)


# -- a numerical fault inside the running firmware ----------------------------------------------


class FragileAgent:
    """Paper agent 3 whose f overflows to inf far outside the flight envelope (|x0| > 1e6)."""

    n = 3

    def __init__(self) -> None:
        self.base = paper_agent(3)

    def f(self, x) -> float:
        return self.base.f(x) + (1e300 * 1e300 if abs(x[0]) > 1e6 else 0.0)

    def g(self, x) -> float:
        return self.base.g(x)

    def d(self, x, t: float) -> float:
        return self.base.d(x, t)


def fragile_agent(index: int = 3) -> FragileAgent:
    return FragileAgent()


def test_a_non_finite_step_in_a_running_agent_is_caught_and_the_agent_recovers(tmp_path):
    skip_without_fifo()
    entry = free_endpoint()
    overrides = ["sim.dt=0.002", "sim.duration=5.0", "sim.rms_window=[4.0, 5.0]"]
    overrides += ['agents.3.model="tests.test_hostile:fragile_agent"']
    proc = swarm_run(
        tmp_path, "--mode", "realtime", "--listen", entry, "--no-record", "--quiet",
        *sets(overrides),
    )  # fmt: skip
    sim_t = [0.0]
    decoder = Decoder(N, M)

    def on_health(key: str, payload: bytes) -> None:
        msg = decoder.decode_health(payload, 3)
        if msg is not None:
            sim_t[0] = float(msg.counters.get("t", 0.0))

    with reaped(proc):
        with Bus(make_config(connect=[entry])) as bus:
            bus.subscribe(keys.agent_health("swarm", 3), on_health)
            meas = bus.publisher(keys.plant_meas("swarm", 3), latest_value=False)
            deadline = time.monotonic() + WAIT
            while sim_t[0] < 1.0 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not (tmp_path / "plant.json").exists(), "the swarm ended before the fault"
            # Passes every message check (finite, in range, right sender, in the stamp
            # window), but f(x) is inf inside the firmware. Stamped a little ahead, it stays
            # the newest measurement for a few steps (the plant's are older until then).
            for _ in range(3):
                stamp = sim_t[0] + 0.1
                step = round(stamp / 0.002)
                seq = time.time_ns() // 1000
                meas.put(encode_meas(3, seq, stamp, step, [1e7, 0.0, 0.0]))
                time.sleep(0.3)
        _, err = wait_done(proc)
    assert proc.returncode == 0, err
    got = json.loads((tmp_path / "metrics.json").read_text())
    agent3 = got["per_agent"]["3"]
    assert agent3["numeric_faults"] >= 1  # caught at the step boundary: u_safe, counted
    assert agent3.get("cmd_invalid_zeroed", 0) == 0  # no NaN or inf ever left the agent
    assert got["plant"]["counters"].get("rejected_cmd_non_finite", 0) == 0
    assert got["diverged"] is False
    assert got["worst_rms_tracking"] < 0.5  # it recovered and tracks again
