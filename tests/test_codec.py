"""Message schemas and the strict msgpack codec (bus.messages, bus.codec)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import codec
from bus.codec import REASONS, Decoder, encode, encode_state
from bus.messages import (
    SCHEMA_VERSION,
    AgentState,
    Health,
    LeaderRef,
    PlantCmd,
    PlantMeas,
    SeqCounter,
)
from firmware_py.signals import LeaderSlot, NeighbourSlot

N, M = 3, 2

finite = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False, allow_infinity=False)
seqs = st.integers(min_value=0, max_value=2**63 - 1)
steps = st.integers(min_value=0, max_value=2**63 - 1)
stamps = st.floats(min_value=-1e10, max_value=1e10, allow_nan=False, allow_infinity=False)
agent_ids = st.integers(min_value=1, max_value=10_000)


def vec(length: int) -> st.SearchStrategy[list[float]]:
    return st.lists(finite, min_size=length, max_size=length)


def state_bytes(**over: object) -> bytes:
    """A valid state (sender 2) as a wire array with fields overridden by index name."""
    arr = [SCHEMA_VERSION, "state", 2, 5, 1.5, 7, [0.5] * (N * M), [0.25] * M]
    names = ["version", "kind", "sender", "seq", "stamp", "step", "x", "nu"]
    for name, value in over.items():
        arr[names.index(name)] = value
    return msgpack.packb(arr)


def only_reason(decoder: Decoder, reason: str) -> bool:
    return decoder.rejected[reason] == 1 and decoder.total_rejected() == 1


# -- round trips ---------------------------------------------------------------


@given(agent_ids, seqs, stamps, steps, vec(N * M), vec(M))
def test_state_round_trip(sender, seq, stamp, step, x, nu):
    d = Decoder(N, M)
    msg = AgentState(sender, seq, stamp, step, x, nu)
    assert d.decode_state(encode(msg), sender) == msg
    assert d.decoded == 1 and d.total_rejected() == 0


@given(seqs, stamps, steps, vec((N + 1) * M))
def test_ref_round_trip(seq, stamp, step, y):
    d = Decoder(N, M)
    msg = LeaderRef(seq=seq, stamp=stamp, step=step, y=y)
    assert d.decode_ref(encode(msg)) == msg


@given(agent_ids, seqs, stamps, steps, vec(N * M), vec(M))
def test_meas_and_cmd_round_trip(sender, seq, stamp, step, x, u):
    d = Decoder(N, M)
    meas = PlantMeas(sender, seq, stamp, step, x)
    cmd = PlantCmd(sender, seq, stamp, step, u)
    assert d.decode_meas(encode(meas), sender) == meas
    assert d.decode_cmd(encode(cmd), sender) == cmd


@given(
    agent_ids,
    seqs,
    stamps,
    st.sampled_from(["agent", "plant", "leader", "recorder"]),
    st.dictionaries(
        st.text(max_size=20),
        st.one_of(
            st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=False, allow_infinity=False)
        ),
        max_size=20,
    ),
)
def test_health_round_trip(sender, seq, stamp, role, counters):
    d = Decoder(N, M)
    msg = Health(sender, seq, stamp, role, counters, step=3)
    assert d.decode_health(encode(msg), sender) == msg


def test_generic_decode_routes_by_key():
    d = Decoder(N, M)
    state = AgentState(4, 1, 0.0, 0, [1.0] * (N * M), [2.0] * M)
    ref = LeaderRef(seq=1, stamp=0.0, step=0, y=[3.0] * ((N + 1) * M))
    meas = PlantMeas(4, 1, 0.0, 0, [1.0] * (N * M))
    cmd = PlantCmd(4, 1, 0.0, 0, [1.0] * M)
    health = Health(4, 1, 0.0, "agent", {"loops": 3})
    assert d.decode("swarm/agent/4/state", encode(state)) == state
    assert d.decode("lab/swarm/leader/ref", encode(ref)) == ref
    assert d.decode("swarm/plant/4/meas", encode(meas)) == meas
    assert d.decode("swarm/plant/4/cmd", encode(cmd)) == cmd
    assert d.decode("swarm/agent/4/health", encode(health)) == health
    assert d.total_rejected() == 0
    # Right bytes on the wrong key: kind or sender do not match.
    assert d.decode("swarm/plant/4/meas", encode(state)) is None
    assert d.decode("swarm/agent/5/state", encode(state)) is None
    assert d.decode("swarm/alive/agent/4", encode(state)) is None
    assert d.rejected["kind"] == 1
    assert d.rejected["sender_mismatch"] == 1
    assert d.rejected["key"] == 1


def test_ints_accepted_as_floats_and_stored_as_floats():
    d = Decoder(N, M)
    msg = d.decode_state(state_bytes(stamp=2, x=[1] * (N * M), nu=[0, 1]), 2)
    assert msg is not None
    assert msg.stamp == 2.0 and type(msg.stamp) is float
    assert all(type(v) is float for v in msg.x + msg.nu)


def test_encode_accepts_numpy_vectors():
    d = Decoder(N, M)
    payload = encode_state(2, 1, np.float64(0.5), 3, np.arange(N * M, dtype=float), np.ones(M))
    msg = d.decode_state(payload, 2)
    assert msg is not None and msg.x == list(map(float, range(N * M))) and msg.nu == [1.0, 1.0]


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        encode({"x": 1})  # type: ignore[arg-type]


def test_leader_ref_fields_after_sender_are_keyword_only():
    with pytest.raises(TypeError):
        LeaderRef(0, 1, 0.0, 0, [0.0])  # type: ignore[misc]
    assert LeaderRef(seq=1, stamp=0.0, step=0, y=[0.0]).sender == 0


def test_seq_counter_increases_and_restarts_above_previous_run():
    first = SeqCounter()
    a, b = first.next(), first.next()
    assert b == a + 1
    # A "restarted" process starts at the clock in microseconds, above what it sent.
    assert SeqCounter().next() > b
    assert SeqCounter(start=0).next() == 0


def test_decoder_rejects_bad_dims():
    with pytest.raises(ValueError):
        Decoder(0, 1)
    with pytest.raises(ValueError):
        Decoder(2, True)  # type: ignore[arg-type]


# -- every rejection reason ---------------------------------------------------

BAD_STATES = [
    ("malformed", b"\xc1"),  # reserved msgpack byte
    ("malformed", b""),
    ("malformed", state_bytes() + b"\x00"),  # trailing bytes
    ("malformed", msgpack.packb({"version": 1})),  # not an array
    ("malformed", b"\x92\x01"),  # truncated array
    ("version", msgpack.packb([])),
    ("version", state_bytes(version=2)),
    ("version", state_bytes(version=True)),
    ("version", state_bytes(version=1.0)),
    ("kind", state_bytes(kind="ref")),
    ("kind", state_bytes(kind=b"state")),
    ("kind", msgpack.packb([1])),
    ("length", msgpack.packb([1, "state", 2, 5, 1.5, 7, [0.5] * (N * M)])),
    ("length", state_bytes(x=[0.5] * (N * M - 1))),
    ("length", state_bytes(nu=[0.5] * (M + 1))),
    ("length", b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1)),
    ("type", state_bytes(sender=2.0)),
    ("type", state_bytes(seq="5")),
    ("type", state_bytes(step=7.0)),
    ("type", state_bytes(stamp=None)),
    ("type", state_bytes(stamp=True)),
    ("type", state_bytes(x=[True] + [0.5] * (N * M - 1))),
    ("type", state_bytes(x=["1"] + [0.5] * (N * M - 1))),
    ("type", state_bytes(nu={"a": 1})),
    ("type", state_bytes(nu=[[0.5], 0.5])),
    ("type", state_bytes(nu=[msgpack.ExtType(1, b"x"), 0.5])),
    ("non_finite", state_bytes(stamp=math.nan)),
    ("non_finite", state_bytes(stamp=-math.inf)),
    ("non_finite", state_bytes(x=[math.nan] + [0.5] * (N * M - 1))),
    ("non_finite", state_bytes(nu=[0.5, math.inf])),
    ("non_finite", state_bytes(nu=[math.inf, -math.inf])),
    ("range", state_bytes(seq=-1)),
    ("range", state_bytes(step=-1)),
    ("range", state_bytes(sender=-2)),
    ("range", state_bytes(stamp=2e10)),
    ("range", state_bytes(x=[1.5e9] + [0.5] * (N * M - 1))),
    ("range", state_bytes(nu=[-(2**62), 0.5])),
    ("sender_mismatch", state_bytes(sender=3)),
]


@pytest.mark.parametrize(("reason", "payload"), BAD_STATES)
def test_state_rejections_are_counted_by_reason(reason, payload):
    d = Decoder(N, M)
    slot = NeighbourSlot(2, 1.0, N, M)
    assert d.decode_state(payload, 2) is None
    assert only_reason(d, reason), d.rejected
    # ... and never touch a slot.
    assert d.decode_state_into(payload, 2, slot) is False
    assert not slot.valid and slot.seq == -1 and slot.x == [0.0] * (N * M)
    assert d.decoded == 0


def test_state_sender_zero_is_out_of_range():
    d = Decoder(N, M)
    assert d.decode_state(state_bytes(sender=0), 0) is None
    assert only_reason(d, "range")


def test_elements_between_bound_and_norm_bound_are_accepted():
    # |v| <= 1e9 each, but the 2-norm exceeds 1e9: the bound is per element.
    d = Decoder(N, M)
    msg = d.decode_state(state_bytes(x=[1e9] * (N * M)), 2)
    assert msg is not None and msg.x == [1e9] * (N * M)


def test_ref_rejections():
    d = Decoder(N, M)
    good = [1, "ref", 0, 1, 0.0, 0, [0.0] * ((N + 1) * M)]
    assert d.decode_ref(msgpack.packb(good)) is not None
    assert d.decode_ref(msgpack.packb(good[:2] + [3] + good[3:])) is None
    assert d.rejected["sender_mismatch"] == 1
    assert d.decode_ref(msgpack.packb(good[:6] + [[0.0] * (N * M)])) is None
    assert d.rejected["length"] == 1
    slot = LeaderSlot(N, M)
    assert d.decode_ref_into(msgpack.packb(good[:6] + [[math.nan] * ((N + 1) * M)]), slot) is False
    assert d.rejected["non_finite"] == 1 and not slot.valid
    assert d.decode_ref_into(msgpack.packb(good), slot, received_at=0.5) is True
    assert slot.valid and slot.seq == 1 and slot.received_at == 0.5


def test_cmd_and_meas_check_their_lengths_and_sender():
    d = Decoder(N, M)
    assert d.decode_cmd(msgpack.packb([1, "cmd", 2, 1, 0.0, 0, [0.0] * (N * M)]), 2) is None
    assert d.decode_meas(msgpack.packb([1, "meas", 2, 1, 0.0, 0, [0.0] * M]), 2) is None
    assert d.rejected["length"] == 2
    assert d.decode_cmd(msgpack.packb([1, "cmd", 2, 1, 0.0, 0, [0.0] * M]), 3) is None
    assert d.rejected["sender_mismatch"] == 1


@pytest.mark.parametrize(
    ("reason", "role", "counters"),
    [
        ("range", "pilot", {}),
        ("type", 3, {}),
        ("type", "agent", [1, 2]),
        ("type", "agent", {"a": True}),
        ("type", "agent", {"a": "1"}),
        ("type", "agent", {b"a": 1}),
        ("non_finite", "agent", {"a": math.nan}),
        ("length", "agent", {"x" * 65: 1}),
        ("length", "agent", {str(i): i for i in range(codec.MAX_COUNTERS + 1)}),
    ],
)
def test_health_rejections(reason, role, counters):
    d = Decoder(N, M)
    payload = msgpack.packb([1, "health", 2, 1, 0.0, 0, role, counters], use_bin_type=True)
    assert d.decode_health(payload, 2) is None
    assert only_reason(d, reason), d.rejected


# -- untrusted input never raises, always counted ------------------------------

DECODE_CALLS = [
    lambda d, p: d.decode_state(p, 2),
    lambda d, p: d.decode_ref(p),
    lambda d, p: d.decode_meas(p, 2),
    lambda d, p: d.decode_cmd(p, 2),
    lambda d, p: d.decode_health(p, 2),
    lambda d, p: d.decode("swarm/agent/2/state", p),
]


def counted_once(d: Decoder, before: int) -> bool:
    return d.decoded + d.total_rejected() == before + 1


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_raise_and_are_counted(payload):
    d = Decoder(N, M)
    for call in DECODE_CALLS:
        before = d.decoded + d.total_rejected()
        call(d, payload)
        assert counted_once(d, before)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda children: (
        st.lists(children, max_size=10) | st.dictionaries(st.text(max_size=4), children, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=150)
@given(
    st.lists(msgpack_values, max_size=9).map(
        lambda tail: [1, "state", 2, 5, 0.0, 0][: len(tail) % 7] + tail
    )
)
def test_arbitrary_msgpack_arrays_never_raise_and_are_counted(arr):
    d = Decoder(N, M)
    payload = msgpack.packb(arr, use_bin_type=True)
    for call in DECODE_CALLS:
        before = d.decoded + d.total_rejected()
        result = call(d, payload)
        assert counted_once(d, before)
        if result is not None:  # anything accepted re-encodes to an equal message
            assert d.decode(_key_of(result), encode(result)) == result


def _key_of(msg: object) -> str:
    kind = {AgentState: "agent/{}/state", LeaderRef: "leader/ref", PlantMeas: "plant/{}/meas"}
    kind |= {PlantCmd: "plant/{}/cmd", Health: "agent/{}/health"}
    return "swarm/" + kind[type(msg)].format(msg.sender)


def test_non_bytes_payloads_are_malformed_not_raised():
    d = Decoder(N, M)
    for payload in (None, "text", 12, [1, 2]):
        assert d.decode_state(payload, 2) is None  # type: ignore[arg-type]
    assert d.rejected["malformed"] == 4
    # Buffer types other than bytes are fine.
    assert d.decode_state(bytearray(state_bytes()), 2) is not None
    assert d.decode_state(memoryview(state_bytes()), 2) is not None


def test_reason_dict_has_every_reason_from_the_start():
    assert set(Decoder(1).rejected) == set(REASONS)


# -- the hot paths: same bytes as packb, fast decode path == field-by-field checks --------

numbers = st.one_of(finite, st.integers(-(2**31), 2**31))


@given(agent_ids, seqs, stamps, steps, st.lists(numbers, max_size=9), st.booleans())
def test_encoders_write_the_bytes_of_packb(sender, seq, stamp, step, values, as_numpy):
    vector = np.array(values, dtype=float) if as_numpy else values
    floats = [float(v) for v in values]
    head = [SCHEMA_VERSION]
    # v stays a list: ``if v:`` is ambiguous for a numpy array (as before).
    assert encode_state(sender, seq, stamp, step, vector, vector, values) == msgpack.packb(
        [*head, "state", sender, seq, float(stamp), step, floats, floats]
        + ([floats] * bool(values))
    )
    assert codec.encode_ref(seq, stamp, step, vector) == msgpack.packb(
        [*head, "ref", 0, seq, float(stamp), step, floats]
    )
    assert codec.encode_meas(sender, seq, stamp, step, vector) == msgpack.packb(
        [*head, "meas", sender, seq, float(stamp), step, floats]
    )
    assert codec.encode_cmd(sender, seq, stamp, step, vector) == msgpack.packb(
        [*head, "cmd", sender, seq, float(stamp), step, floats]
    )


def test_encoder_reused_after_a_failed_pack_and_from_other_threads():
    import threading

    good = encode_state(2, 5, 1.5, 7, [0.5] * 3, [0.25])
    with pytest.raises(OverflowError):
        encode_state(2, 2**64, 1.5, 7, [0.5] * 3, [0.25])  # a seq msgpack cannot hold
    assert encode_state(2, 5, 1.5, 7, [0.5] * 3, [0.25]) == good
    seen: list[bytes] = []
    workers = [
        threading.Thread(
            target=lambda: seen.extend(
                encode_state(2, 5, 1.5, 7, [0.5] * 3, [0.25]) for _ in range(200)
            )
        )
        for _ in range(4)
    ]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert seen == [good] * 800


def _near_valid(draw_value: st.SearchStrategy) -> st.SearchStrategy[list]:
    """Valid wire arrays of every kind with some fields replaced by odd values."""
    length_x, length_y, length_v = N * M, (N + 1) * M, (N + 2) * M
    odd_float = st.sampled_from([math.nan, math.inf, -math.inf, 2e9, 1e9, -1e9, 0, 1, True])
    element = st.one_of(finite, odd_float)
    valid = st.one_of(
        st.tuples(st.just("state"), st.just([vec(length_x), vec(M)])),
        st.tuples(st.just("state"), st.just([vec(length_x), vec(M), vec(length_v)])),
        st.tuples(st.just("ref"), st.just([vec(length_y)])),
        st.tuples(st.just("meas"), st.just([vec(length_x)])),
        st.tuples(st.just("cmd"), st.just([vec(M)])),
    )

    @st.composite
    def build(draw: st.DrawFn) -> list:
        kind, vectors = draw(valid)
        sender = 0 if kind == "ref" else 2
        arr = [1, kind, sender, draw(seqs), draw(stamps), draw(steps)]
        arr += [draw(v) for v in vectors]
        for _ in range(draw(st.integers(0, 3))):
            index = draw(st.integers(0, len(arr) - 1))
            vector_field = index >= 6 and type(arr[index]) is list and arr[index]
            if vector_field and draw(st.booleans()):  # one element of a vector
                vector = list(arr[index])
                vector[draw(st.integers(0, len(vector) - 1))] = draw(element)
                arr[index] = vector
            else:
                arr[index] = draw(draw_value)
        return arr

    return build()


@settings(max_examples=400)
@given(_near_valid(st.one_of(msgpack_values, st.sampled_from([0, 1, 2, -1, 1.0, 2e10, math.nan]))))
def test_fast_decode_path_agrees_with_the_field_checks(arr):
    payload = msgpack.packb(arr, use_bin_type=True)
    fast, checks = Decoder(N, M), Decoder(N, M)
    for call, slow in [
        (fast.parse_state_v, checks._parse_state_v_checks),
        (lambda p, s: fast.parse_ref(p, s), checks._parse_ref_checks),
        (fast.parse_meas, lambda p, s: checks._agent_vector_msg_checks(p, s, "meas", N * M)),
        (fast.parse_cmd, lambda p, s: checks._agent_vector_msg_checks(p, s, "cmd", M)),
    ]:
        for sender in (0, 2):
            got, want = call(payload, sender), slow(payload, sender)
            assert got == want
            if got is not None:  # the same objects' types, too (floats stay floats)
                assert [type(f) for f in got] == [type(f) for f in want]
    assert fast.rejected == checks.rejected and fast.decoded == checks.decoded
