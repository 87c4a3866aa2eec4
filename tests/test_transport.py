"""Zenoh transport (bus.transport) over real sessions on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import pytest
import zenoh

from bus import keys
from bus.codec import encode_state
from bus.neighbours import NeighbourTable
from bus.transport import Bus, make_config
from tests import helpers
from tests.helpers import free_endpoint

REPO = Path(__file__).resolve().parents[1]
WAIT = 20.0  # generous upper bound on every wait; tests pass as soon as the event happens
wait_until = partial(helpers.wait_until, timeout=WAIT)


def publish_until(publisher, payload: Callable[[int], bytes], done: Callable[[], bool]) -> bool:
    """Publish payload(k) every 10 ms until done() (discovery takes a moment) or WAIT."""
    deadline = time.monotonic() + WAIT
    k = 0
    while time.monotonic() < deadline:
        if done():
            return True
        publisher.put(payload(k))
        k += 1
        time.sleep(0.01)
    return done()


# -- config --------------------------------------------------------------------


def test_make_config_defaults_to_a_listening_peer_without_multicast():
    config = make_config()
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("connect/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_make_config_sets_endpoints_mode_and_extra_keys():
    config = make_config(
        mode="client",
        connect=["tcp/127.0.0.1:7447"],
        multicast_scouting=True,
        extra={"transport/unicast/max_links": 2, "metadata": {"name": "agent-3"}},
    )
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is True
    assert json.loads(config.get_json("transport/unicast/max_links")) == 2
    assert json.loads(config.get_json("metadata")) == {"name": "agent-3"}


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"mode": "server"}, "mode"),
        ({"listen": ["127.0.0.1:7447"]}, "endpoint"),
        ({"extra": {"no/such/key": 1}}, "no/such/key"),
        ({"extra": {"transport/unicast/max_links": "many"}}, "max_links"),
    ],
)
def test_make_config_rejects_bad_input_naming_it(kwargs, named):
    with pytest.raises(ValueError, match=named):
        make_config(**kwargs)


def test_closed_bus_refuses_and_publisher_counts_failures():
    bus = Bus(make_config(listen=[free_endpoint()]))
    with pytest.raises(RuntimeError):
        bus.session  # noqa: B018
    with bus:
        publisher = bus.publisher(keys.agent_state("swarm", 1))
        assert publisher.put(b"x") and publisher.sent == 1
    assert publisher.put(b"x") is False  # session closed: counted, not raised
    assert publisher.errors == 1 and publisher.last_error
    bus.close()  # idempotent


def test_publisher_qos_follows_the_key():
    with Bus(make_config(listen=[free_endpoint()])) as bus:
        state = bus.publisher(keys.agent_state("swarm", 1))
        health = bus.publisher(keys.agent_health("swarm", 1))
        events = bus.publisher("swarm/events", latest_value=False)
        assert state._publisher.congestion_control == zenoh.CongestionControl.DROP
        assert state._publisher.priority == zenoh.Priority.REAL_TIME
        assert health._publisher.congestion_control == zenoh.CongestionControl.DROP
        assert health._publisher.priority == zenoh.Priority.DATA_LOW
        assert events._publisher.congestion_control == zenoh.CongestionControl.BLOCK
        assert events._publisher.priority == zenoh.Priority.DATA


def test_peers_mesh_through_an_entry_point_and_callback_errors_are_contained():
    # hub listens; two leaves only connect to the hub and must still reach each other
    # (peers do not relay, so this needs the default listen + gossip).
    hub_endpoint = free_endpoint()
    with (
        Bus(make_config(listen=[hub_endpoint])),
        Bus(make_config(connect=[hub_endpoint])) as sender,
        Bus(make_config(connect=[hub_endpoint])) as receiver,
    ):
        got: list[tuple[str, bytes]] = []

        def flaky(key: str, payload: bytes) -> None:
            got.append((key, payload))
            if len(got) % 2 == 1:
                raise RuntimeError("callback bug")

        subscription = receiver.subscribe(keys.all_agent_states(), flaky)
        publisher = sender.publisher(keys.agent_state("swarm", 7))
        assert publish_until(publisher, lambda k: b"p%d" % k, lambda: len(got) >= 4)
        assert got[0][0] == "swarm/agent/7/state" and got[0][1].startswith(b"p")
        # Every other call raised, yet delivery went on and every raise was counted.
        assert subscription.errors >= 2 and "callback bug" in subscription.last_error
        assert subscription.received >= len(got) >= 4


# -- two OS processes ---------------------------------------------------------

# The peer: connects to the test's endpoint, declares agent/2's liveliness token and
# publishes agent 2's state (x[i] = step + i/10, nu = [-step, -step]) plus, every 5th message,
# garbage on the same key; closes its session and exits when told "stop" on stdin.
PEER = r"""
import sys, threading, time
from bus import keys
from bus.codec import encode_state
from bus.transport import Bus, make_config

stop = threading.Event()
with Bus(make_config(connect=[sys.argv[1]])) as bus:
    bus.declare_liveliness("agent", 2)
    publisher = bus.publisher(keys.agent_state("swarm", 2))

    def run():
        step = 0
        while not stop.wait(0.005):
            if step % 5 == 4:
                publisher.put(b"\xc1 not msgpack")
            x = [step + i / 10 for i in range(4)]
            publisher.put(encode_state(2, step, 0.001 * step, step, x, [-float(step)] * 2))
            step += 1

    thread = threading.Thread(target=run)
    thread.start()
    print("up", flush=True)
    sys.stdin.readline()
    stop.set()
    thread.join(10)
print("closed", flush=True)
"""


def test_state_and_liveliness_between_two_processes():
    endpoint = free_endpoint()
    with Bus(make_config(listen=[endpoint])) as bus:
        changes: list[tuple[str, int, bool]] = []
        lock = threading.Lock()

        def on_change(role: str, process_id: int, alive: bool) -> None:
            with lock:
                changes.append((role, process_id, alive))

        watcher = bus.watch_liveliness(on_change)
        table = NeighbourTable({2: 1.0}, n=2, m=2)
        bus.feed_neighbours(table)
        assert not watcher.is_alive("agent", 2)

        peer = subprocess.Popen(
            [sys.executable, "-c", PEER, endpoint],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert watcher.wait_alive("agent", 2, WAIT), "peer's liveliness token never seen"
            assert ("agent", 2) in bus.alive(timeout=2.0)

            # States arrive through codec + transport + neighbour table.
            assert table.wait_for_step(20, WAIT), table.counters()
            with table.lock:
                slot = table.slot(2)
                step, x, nu, stamp = slot.step, list(slot.x), list(slot.nu), slot.stamp
            assert x == [step + i / 10 for i in range(4)] and nu == [-float(step)] * 2
            assert stamp == pytest.approx(0.001 * step)
            assert wait_until(lambda: table.rejected["malformed"] > 0), table.counters()
            assert table.rejected["sender_mismatch"] == 0 and table.accepted >= 1

            # The peer closes its session: its token goes away.
            out, err = peer.communicate("stop\n", timeout=WAIT)
            assert peer.returncode == 0, err
            assert out.split() == ["up", "closed"]
            assert watcher.wait_gone("agent", 2, WAIT), "peer's token never went away"
            with lock:
                assert changes[0] == ("agent", 2, True) and changes[-1] == ("agent", 2, False)
            assert watcher.errors == 0
        finally:
            if peer.poll() is None:
                peer.kill()
                peer.communicate(timeout=WAIT)


def test_feed_neighbours_only_subscribes_to_neighbours():
    endpoint = free_endpoint()
    with (
        Bus(make_config(listen=[endpoint])) as receiver,
        Bus(make_config(connect=[endpoint])) as sender,
    ):
        table = NeighbourTable({3: 1.0}, n=1, m=1)
        receiver.feed_neighbours(table)
        other = sender.publisher(keys.agent_state("swarm", 4))
        mine = sender.publisher(keys.agent_state("swarm", 3))

        def both(k: int) -> bytes:
            other.put(encode_state(4, k, 0.0, k, [4.0], [4.0]))
            return encode_state(3, k, 0.0, k, [3.0], [3.0])

        assert publish_until(mine, both, lambda: table.all_at_step(3))
        assert table.slot(3).x == [3.0]
        # Agent 4 is not a neighbour: not subscribed, so not even counted as rejected.
        assert table.rejected["not_neighbour"] == 0
