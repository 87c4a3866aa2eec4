"""Neighbour and leader tables (bus.neighbours)."""

from __future__ import annotations

import math
import sys
import threading

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus.codec import encode_ref, encode_state
from bus.neighbours import LeaderTable, NeighbourTable

N, M = 2, 2


def state(sender: int, seq: int, step: int = 0, value: float = 1.0, stamp: float = 0.0) -> bytes:
    return encode_state(sender, seq, stamp, step, [value] * (N * M), [value] * M)


def make_table() -> NeighbourTable:
    return NeighbourTable({3: 0.5, 2: 1.0}, N, M)


def test_slots_are_preallocated_in_id_order_with_weights():
    table = make_table()
    assert table.ids == [2, 3]
    assert [s.weight for s in table.slots] == [1.0, 0.5]
    assert table.slot(3) is table.slots[1]
    assert len(table.slot(2).x) == N * M and len(table.slot(2).nu) == M
    with pytest.raises(KeyError):
        table.slot(4)


def test_offer_stores_a_valid_state():
    table = make_table()
    x_list = table.slot(2).x
    assert table.offer(state(2, 10, step=4, value=2.5, stamp=1.0), 2, received_at=1.25)
    slot = table.slot(2)
    assert slot.x is x_list  # written in place, not replaced
    assert slot.x == [2.5] * (N * M) and slot.nu == [2.5] * M
    assert (slot.seq, slot.step, slot.stamp, slot.received_at, slot.valid) == (
        10,
        4,
        1.0,
        1.25,
        True,
    )
    assert table.accepted == 1 and sum(table.rejected.values()) == 0
    assert not table.slot(3).valid


def test_duplicate_and_stale_seq_are_dropped_and_counted():
    table = make_table()
    assert table.offer(state(2, 10, value=1.0), 2, 0.0)
    assert not table.offer(state(2, 10, value=9.0), 2, 0.0)  # replay of the same seq
    assert not table.offer(state(2, 9, value=9.0), 2, 0.0)  # reordered, older
    assert table.slot(2).x == [1.0] * (N * M) and table.slot(2).seq == 10
    assert table.rejected["duplicate"] == 1 and table.rejected["stale_seq"] == 1
    assert table.offer(state(2, 11, value=3.0), 2, 0.0)
    assert table.slot(2).x == [3.0] * (N * M)
    assert table.accepted == 2


def test_not_neighbour_and_sender_mismatch_are_counted():
    table = make_table()
    assert not table.offer(state(5, 1), 5, 0.0)
    assert table.rejected["not_neighbour"] == 1
    # Agent 3 publishing as 2 on 3's key: rejected by the decoder, merged in the same dict.
    assert not table.offer(state(2, 1), 3, 0.0)
    assert table.rejected["sender_mismatch"] == 1
    assert table.accepted == 0 and not table.slot(3).valid


def test_rejected_message_never_half_writes_a_slot():
    table = make_table()
    assert table.offer(state(2, 1, step=1, value=1.0, stamp=0.5), 2, 0.6)
    before = (list(table.slot(2).x), list(table.slot(2).nu), 1, 1, 0.5, 0.6)
    # x is valid (and would be written first), nu is not: nothing may change.
    bad = msgpack.packb([1, "state", 2, 2, 0.7, 2, [7.0] * (N * M), [7.0, math.nan]])
    assert not table.offer(bad, 2, 0.8)
    slot = table.slot(2)
    assert (slot.x, slot.nu, slot.seq, slot.step, slot.stamp, slot.received_at) == before
    assert table.rejected["non_finite"] == 1


@given(st.lists(st.integers(min_value=0, max_value=50), max_size=40))
def test_held_seq_is_the_running_maximum(seqs):
    table = make_table()
    results = [table.offer(state(2, s, value=float(s)), 2, 0.0) for s in seqs]
    best = -1
    for s, accepted in zip(seqs, results, strict=True):
        assert accepted == (s > best)
        best = max(best, s)
    assert table.slot(2).seq == best
    if seqs:
        assert table.slot(2).x == [float(best)] * (N * M)
    dropped = table.rejected["duplicate"] + table.rejected["stale_seq"]
    assert table.accepted + dropped == len(seqs)


def test_reset_accepts_a_restarted_publisher():
    table = make_table()
    assert table.offer(state(2, 100), 2, 0.0)
    assert not table.offer(state(2, 0), 2, 0.0)
    table.reset(2)
    assert not table.slot(2).valid and table.slot(2).step == -1
    assert table.offer(state(2, 0), 2, 0.0)


def test_lockstep_step_queries():
    table = make_table()
    assert not table.all_at_step(0)
    assert table.missing_at_step(0) == [2, 3]
    table.offer(state(2, 1, step=5), 2, 0.0)
    table.offer(state(3, 1, step=4), 3, 0.0)
    assert table.all_at_step(4) and not table.all_at_step(5)
    assert table.missing_at_step(5) == [3]
    assert not table.wait_for_step(5, timeout=0.01)


def test_wait_for_step_wakes_when_the_last_neighbour_arrives():
    table = make_table()
    table.offer(state(2, 1, step=1), 2, 0.0)
    waiting = threading.Event()
    result: list[bool] = []

    def waiter() -> None:
        waiting.set()
        result.append(table.wait_for_step(1, timeout=10.0))

    thread = threading.Thread(target=waiter)
    thread.start()
    assert waiting.wait(5.0)
    table.offer(state(3, 1, step=1), 3, 0.0)
    thread.join(10.0)
    assert result == [True]


@pytest.mark.parametrize("kind", ["neighbours", "leader"])
def test_offer_wakes_a_blocked_waiter_long_before_its_timeout(kind):
    # offer notifies only while someone waits (_waiting): a waiter that is already
    # blocked must be woken by the offer, not by its (long) timeout.
    if kind == "neighbours":
        table = NeighbourTable({2: 1.0}, N, M)
        payload, offer = state(2, 1, step=1), lambda p: table.offer(p, 2, 0.0)
    else:
        table = LeaderTable(N, M)
        payload = encode_ref(1, 0.0, 1, [0.0] * ((N + 1) * M))
        offer = lambda p: table.offer(p, 0.0)  # noqa: E731
    result: list[bool] = []
    thread = threading.Thread(target=lambda: result.append(table.wait_for_step(1, 60.0)))
    thread.start()
    while True:  # the waiter holds the lock until it blocks in wait(), so this is exact
        with table.lock:
            if table._waiting == 1:
                break
    assert offer(payload)
    thread.join(30.0)
    assert not thread.is_alive() and result == [True]
    assert table._waiting == 0


def test_max_age():
    table = make_table()
    assert table.max_age(1.0) == math.inf
    table.offer(state(2, 1, stamp=0.5), 2, 0.0)
    table.offer(state(3, 1, stamp=0.75), 3, 0.0)
    assert table.max_age(1.0) == pytest.approx(0.5)
    assert NeighbourTable({}, N, M).max_age(1.0) == 0.0


def test_copy_to_gives_consistent_snapshots_while_a_thread_writes():
    # Each message has x = nu = stamp = step = seq; a torn read would mix them.
    table = make_table()
    stop = threading.Event()

    def writer() -> None:
        seq = 0
        while not stop.is_set() and seq < 200_000:
            seq += 1
            table.offer(state(2, seq, step=seq, value=float(seq), stamp=float(seq)), 2, 0.0)

    snapshot = table.snapshot()
    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as CPython allows
    thread = threading.Thread(target=writer)
    thread.start()
    try:
        for _ in range(2000):
            table.copy_to(snapshot)
            s = snapshot[0]
            if s.valid:
                assert set(s.x) == {float(s.seq)} and set(s.nu) == {float(s.seq)}
                assert s.stamp == float(s.seq) and s.step == s.seq
    finally:
        stop.set()
        thread.join(10.0)
        sys.setswitchinterval(old_interval)
    assert table.slot(2).seq >= 1 and not thread.is_alive()


def test_counters_include_accepted_and_every_reason():
    table = make_table()
    table.offer(state(2, 1), 2, 0.0)
    counters = table.counters()
    assert counters["accepted"] == 1
    for reason in ("malformed", "duplicate", "stale_seq", "not_neighbour", "sender_mismatch"):
        assert counters[reason] == 0


@pytest.mark.parametrize("neighbours", [{0: 1.0}, {-1: 1.0}, {2: 0.0}, {2: math.nan}])
def test_bad_neighbour_sets_raise(neighbours):
    with pytest.raises(ValueError):
        NeighbourTable(neighbours, N, M)


def test_leader_table():
    table = LeaderTable(N, M)
    y = [float(i) for i in range((N + 1) * M)]
    assert table.offer(encode_ref(5, 1.0, 2, y), received_at=1.5)
    assert table.slot.y == y and table.slot.step == 2 and table.slot.received_at == 1.5
    assert not table.offer(encode_ref(5, 1.0, 2, y), 0.0)
    assert not table.offer(encode_ref(4, 1.0, 2, y), 0.0)
    assert not table.offer(encode_ref(6, 1.0, 3, y, sender=2), 0.0)
    assert not table.offer(encode_ref(6, 1.0, 3, y), 0.0, key_sender=2)
    assert not table.offer(encode_ref(6, 1.0, 3, y[:-1]), 0.0)
    r = table.rejected
    assert (r["duplicate"], r["stale_seq"], r["sender_mismatch"]) == (1, 1, 1)
    assert (r["not_neighbour"], r["length"]) == (1, 1)
    assert table.slot.seq == 5 and table.at_step(2) and not table.at_step(3)
    assert table.age(2.0) == pytest.approx(1.0)
    assert not table.wait_for_step(3, timeout=0.01)
    table.reset()
    assert not table.slot.valid and table.offer(encode_ref(0, 1.0, 0, y), 0.0)
