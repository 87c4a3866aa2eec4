"""tools.lockstep_inbox: lockstep inputs from Zenoh ring channels, over real Zenoh sessions."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from bus.transport import Bus, make_config
from tests.helpers import free_endpoint
from tools.lockstep_inbox import WATCH_S, LockstepInbox

WAIT = 30.0  # upper bound on every wait; tests finish as soon as the event happens


@pytest.fixture
def buses() -> Iterator[tuple[Bus, Bus]]:
    """Two sessions on loopback: the inbox's, and a remote one that publishes to it."""
    endpoint = free_endpoint()
    with Bus(make_config(listen=[endpoint])) as here, Bus(make_config(connect=[endpoint])) as there:
        yield here, there


def settle(inbox: LockstepInbox, pub: zenoh.Publisher, slot: int) -> None:
    """Put until the inbox hears the remote publisher (the subscription has propagated)."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        pub.put(b"hello")
        if inbox.take(0.05, slot):
            return
    raise AssertionError("the inbox never heard the remote publisher")


def test_take_returns_every_key_and_keeps_the_order_within_a_key(buses):
    here, there = buses
    inbox = LockstepInbox()
    meas = inbox.add(here, "t/plant/1/meas", "meas", 1)
    state = inbox.add(here, "t/agent/2/state", "state", 2)
    pub_meas = there.session.declare_publisher("t/plant/1/meas")
    pub_state = there.session.declare_publisher("t/agent/2/state")
    settle(inbox, pub_meas, meas)
    settle(inbox, pub_state, state)
    inbox.take()
    for k in range(5):
        pub_state.put(b"s%d" % k)
    pub_meas.put(b"m")
    got: list[tuple[str, int, bytes]] = []
    deadline = time.monotonic() + WAIT
    while len(got) < 6 and time.monotonic() < deadline:
        # Blocks on the meas; the states come with it (late hellos of settle left out).
        got += [item for item in inbox.take(0.1, meas) if item[2] != b"hello"]
    assert [g for g in got if g[0] == "state"] == [("state", 2, b"s%d" % k) for k in range(5)]
    assert ("meas", 1, b"m") in got and len(got) == 6
    assert inbox.dropped == 0


def test_a_quiet_wait_ends_at_its_timeout_through_a_local_wake(buses):
    here, _there = buses
    inbox = LockstepInbox()
    slot = inbox.add(here, "t/plant/1/meas", "meas", 1)
    started = time.monotonic()
    assert inbox.take(0.2, slot) == []
    assert time.monotonic() - started >= 0.2
    assert inbox.wakeups == 1 and inbox.received == 0


def test_wake_ends_a_blocked_take_at_once(buses):
    here, _there = buses
    inbox = LockstepInbox()
    slot = inbox.add(here, "t/plant/1/meas", "meas", 1)
    threading.Timer(0.1, inbox.wake).start()
    started = time.monotonic()
    assert inbox.take(WAIT, slot) == []
    assert time.monotonic() - started < WAIT / 2  # not the watchdog: the wake
    assert inbox.wakeups == 1


def test_an_empty_payload_from_outside_is_data_not_a_wake(buses):
    here, there = buses
    inbox = LockstepInbox()
    slot = inbox.add(here, "t/plant/1/meas", "meas", 1)
    pub = there.session.declare_publisher("t/plant/1/meas")
    settle(inbox, pub, slot)
    pub.put(b"")  # forged: no token
    got: list[tuple[str, int, bytes]] = []
    deadline = time.monotonic() + WAIT
    while not got and time.monotonic() < deadline:  # a take may end early on a late wake
        got = [item for item in inbox.take(0.5, slot) if item[2] != b"hello"]
    assert got == [("meas", 1, b"")]  # a wake would never come out of take


def test_a_flood_is_bounded_by_the_ring_and_counted(buses):
    here, _there = buses
    inbox = LockstepInbox(capacity=8)
    slot = inbox.add(here, "t/plant/1/meas", "meas", 1)
    pub = here.session.declare_publisher("t/plant/1/meas")  # same session: delivered locally
    for k in range(100):
        pub.put(b"%d" % k)
    got = inbox.take(WAIT, slot)
    assert [p for _, _, p in got] == [b"%d" % k for k in range(92, 100)]  # the newest 8
    assert inbox.dropped == 1


def test_put_hands_items_over_in_order_counts_what_it_drops_and_wakes_a_take(buses):
    inbox = LockstepInbox(limit=3)
    for k in range(5):
        inbox.put("state", 2, b"%d" % k)
    assert inbox.take() == [("state", 2, b"0"), ("state", 2, b"1"), ("state", 2, b"2")]
    assert inbox.dropped == 2 and inbox.received == 3
    assert inbox.take() == []
    # Without rings, a take waits for put; with rings, put wakes the ring being waited on.
    threading.Timer(0.05, inbox.put, ("meas", 1, b"x")).start()
    assert inbox.take(timeout=WAIT) == [("meas", 1, b"x")]
    here, _there = buses
    slot = inbox.add(here, "t/plant/1/meas", "meas", 1)
    threading.Timer(0.05 + WATCH_S, inbox.put, ("meas", 1, b"y")).start()
    started = time.monotonic()
    assert inbox.take(timeout=WAIT, wait_on=slot) == [("meas", 1, b"y")]
    assert time.monotonic() - started < WAIT / 2  # woken by the put, not the watchdog
