"""Worker processes of ``swarm bench`` (``python -m tools.bench_workers KIND ...``).

Each worker prints one JSON object on its last stdout line; ``oneway-recv`` first
prints ``{"ready": true}`` once it is subscribed. Kept apart from ``tools.bench`` so
that a measurement runs in a process of its own: no Progress display, no other
Zenoh session, scheduling and GC settings that do not leak into the bench.

* ``oneway-recv`` / ``oneway-send``: one-way latency of an agent state through the
  project's path (``encode_state`` -> ``Bus`` publisher -> ``Bus.feed_neighbours``
  -> ``NeighbourTable.offer``) and through bare ``zenoh`` (same payload size, same
  QoS, a callback), interleaved in one run, both stamped with ``time.monotonic_ns``.
* ``loop``: ``FixedStepLoop`` at 1 kHz with a recorded agent step inside
  (``AgentNode`` fed recorded payloads) and the sleep-only baseline, same settings.
* ``bare-ring``: one of three bare Zenoh processes that each put one message per
  ms and receive two (their ring neighbours'): the CPU floor of an agent process.
* ``busy-loop``: a load generator for "real time on a busy laptop" (issue 14): one
  process spinning at normal priority (SCHED_OTHER, nice 0), pinned to one core, for
  ``--seconds`` or until SIGTERM. ``swarm bench`` runs the real-time swarm beside it.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import threading
import time
from array import array
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from bus import keys
from bus.codec import encode_state
from bus.neighbours import NeighbourTable
from bus.transport import Bus, make_config
from firmware_py.loop import FixedStepLoop

NS = "bench"
SENDER_ID = 2  # the state's sender id; the receiver holds it as its only neighbour
RAW_KEY = f"{NS}/raw/oneway"
STAMP_BYTES = 8


def _emit(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def percentiles_us(samples_ns: np.ndarray) -> dict[str, float | int]:
    """p50/p90/p99/max/mean in microseconds of a sample array in nanoseconds."""
    if samples_ns.size == 0:
        return {"count": 0, "p50": float("nan"), "p90": float("nan"), "p99": float("nan")}
    us = samples_ns.astype(np.float64) / 1e3
    p50, p90, p99 = np.percentile(us, [50.0, 90.0, 99.0])
    return {
        "count": int(us.size),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(us.max()),
        "mean": float(us.mean()),
    }


def state_vectors(n: int, m: int) -> tuple[list[float], list[float], list[float]]:
    """x, nu, v of an agent state of order n with m axes (non-trivial floats)."""
    x = [0.1 + 0.37 * k for k in range(n * m)]
    nu = [0.5 - 0.11 * a for a in range(m)]
    v = [1.0 / (k + 3) for k in range((n + 2) * m)]
    return x, nu, v


def state_payload_bytes(n: int, m: int) -> int:
    x, nu, v = state_vectors(n, m)
    return len(encode_state(SENDER_ID, 1, 1234.5678, 1, x, nu, v))


# -- one-way latency --------------------------------------------------------------------------


class _Samples:
    """Preallocated latency samples filled from Zenoh's threads (index -> ns)."""

    def __init__(self, total: int, warmup: int) -> None:
        self.values = array("q", bytes(8 * total))
        self.seen = bytearray(total)
        self.warmup = warmup
        self.received = 0
        self.out_of_range = 0
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.total = total

    def record(self, index: int, latency_ns: int) -> None:
        with self.lock:
            if not 0 <= index < self.total or self.seen[index]:
                self.out_of_range += 1
                return
            self.seen[index] = 1
            self.values[index] = latency_ns
            self.received += 1
            if self.received == self.total:
                self.done.set()

    def summary(self) -> dict[str, Any]:
        with self.lock:
            seen = np.frombuffer(bytes(self.seen), dtype=np.uint8).astype(bool)
            vals = np.frombuffer(self.values, dtype=np.int64).copy()
        keep = seen.copy()
        keep[: self.warmup] = False
        out = percentiles_us(vals[keep])
        out["lost"] = int((~seen[self.warmup :]).sum())
        out["rejected"] = self.out_of_range
        return out


class _TimedTable(NeighbourTable):
    """A NeighbourTable that stamps the arrival once ``offer`` stored the sample.

    It also keeps how long ``offer`` itself took (decode + store, ``offer_ns``): the
    receiving end's share of our extra. Its entry stamp is in our path, never in raw's.
    """

    def __init__(self, samples: _Samples, n: int, m: int) -> None:
        super().__init__({SENDER_ID: 1.0}, n, m)
        self.samples = samples
        self.slot_of_sender = self.slot(SENDER_ID)
        self.offer_ns = _Samples(samples.total, samples.warmup)

    def offer(self, payload: bytes, key_sender: int, received_at: float) -> bool:
        entered = time.monotonic_ns()
        ok = super().offer(payload, key_sender, received_at)
        if ok:
            now = time.monotonic_ns()
            slot = self.slot_of_sender
            self.samples.record(slot.seq - 1, now - round(slot.stamp * 1e9))
            self.offer_ns.record(slot.seq - 1, now - entered)
        return ok


def oneway_recv(args: argparse.Namespace) -> int:
    total = args.warmup + args.samples
    ours = _Samples(total, args.warmup)
    raw = _Samples(total, args.warmup)
    table = _TimedTable(ours, args.n, args.m)

    def on_raw(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        now = time.monotonic_ns()
        sent = int.from_bytes(payload[:STAMP_BYTES], "little")
        index = int.from_bytes(payload[STAMP_BYTES : STAMP_BYTES + 4], "little")
        raw.record(index, now - sent)

    with Bus(make_config(listen=[args.listen]), ns=NS) as bus:
        bus.feed_neighbours(table)
        raw_sub = bus.session.declare_subscriber(RAW_KEY, on_raw)
        _emit({"ready": True})
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:
            if ours.done.is_set() and raw.done.is_set():
                break
            time.sleep(0.05)
        raw_sub.undeclare()
        result = {
            "ours": ours.summary(),
            "raw": raw.summary(),
            "ours_offer": table.offer_ns.summary(),
            "table_rejected": {k: v for k, v in table.rejected.items() if v},
        }
    _emit(result)
    return 0


def oneway_send(args: argparse.Namespace) -> int:
    total = args.warmup + args.samples
    x, nu, v = state_vectors(args.n, args.m)
    size = state_payload_bytes(args.n, args.m)
    pad = bytes(max(0, size - STAMP_BYTES - 4))
    with Bus(make_config(connect=[args.connect]), ns=NS) as bus:
        ours = bus.publisher(keys.agent_state(NS, SENDER_ID))
        # The same QoS as Bus.publisher gives the control path, so the ratio is our code only.
        raw = bus.session.declare_publisher(
            RAW_KEY,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        deadline = time.monotonic() + args.timeout
        while not raw.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # let the second subscription's declaration arrive too
        monotonic_ns = time.monotonic_ns
        counter = [0, 0]
        # Stamp -> put returned, per path: the sending end's share (our codec + wrapper).
        send_ours, send_raw = _Samples(total, args.warmup), _Samples(total, args.warmup)

        def step(_k: int, _t: float) -> bool:
            # Alternate our path and bare zenoh (by count: an overrun skips deadlines).
            if counter[0] == counter[1]:
                i = counter[0]
                now = monotonic_ns()
                ours.put(encode_state(SENDER_ID, i + 1, now * 1e-9, i, x, nu, v))
                send_ours.record(i, monotonic_ns() - now)
                counter[0] = i + 1
            else:
                i = counter[1]
                now = monotonic_ns()
                raw.put(now.to_bytes(STAMP_BYTES, "little") + i.to_bytes(4, "little") + pad)
                send_raw.record(i, monotonic_ns() - now)
                counter[1] = i + 1
            return counter[1] < total

        loop = FixedStepLoop(args.period / 2, spin_s=0.0001)
        loop.run(step)
        time.sleep(0.3)  # the last samples leave before the session closes
        raw.undeclare()
    _emit(
        {
            "sent_ours": counter[0],
            "sent_raw": counter[1],
            "payload_bytes": size,
            "send_ours": send_ours.summary(),
            "send_raw": send_raw.summary(),
        }
    )
    return 0


# -- loop jitter ------------------------------------------------------------------------------


def _discard(_payload: bytes) -> None:
    """A publisher that publishes nowhere (the replayed agent's state and cmd)."""


def loop_worker(args: argparse.Namespace) -> int:
    from bus.agent_step import AgentStep
    from firmware_py.realtime import restore_scheduling, try_realtime
    from sitl.scenario import load

    with open(args.recording, "rb") as f:
        rec = pickle.load(f)
    sc = load(rec["scenario"], rec["overrides"])
    node = sc.make_node(rec["agent_id"])
    # The agent step every host runs; what it publishes goes nowhere here.
    agent = AgentStep(node, _discard, _discard, sc.dt, sc.state_every)
    events: list[tuple[float, list[tuple[str, int, bytes]]]] = rec["events"]
    expected_u: list[list[float]] = rec["u"]
    warmup = rec["warmup"]
    n_steps = max(1, round(args.seconds / args.period))
    if warmup + n_steps > len(events):
        raise SystemExit(f"loop: recording has {len(events)} steps, need {warmup + n_steps}")
    mismatches = [0]
    cursor = [0]

    def agent_step(k: int) -> None:
        t, items = events[k]
        agent.step(k, t, items)
        if node.controller.u != expected_u[k]:
            mismatches[0] += 1

    for k in range(warmup):
        agent_step(k)
    cursor[0] = warmup

    def step(_k: int, _deadline: float) -> None:
        # Indexed by our own counter: a skipped deadline must not skip recorded inputs.
        k = cursor[0]
        agent_step(k)
        cursor[0] = k + 1

    sched: dict[str, Any] = {}
    previous = None
    if args.rt_priority:
        info = try_realtime(priority=args.rt_priority, timer_slack_ns=1000)
        previous = info["previous"]
        sched = {"sched": info.get("sched"), "priority": info.get("priority")}
        if "reason" in info:
            sched["reason"] = info["reason"]
    else:
        sched = {"sched": "SCHED_OTHER", "priority": 0}
    try:
        bare = FixedStepLoop(args.period, spin_s=args.spin, disable_gc=True).run_bare(n_steps)
        loaded = FixedStepLoop(args.period, spin_s=args.spin, disable_gc=True).run(
            step, max_steps=n_steps
        )
    finally:
        if previous is not None:
            restore_scheduling(previous)
    _emit(
        {
            "loop": loaded.as_dict(),
            "bare": bare.as_dict(),
            "replay_mismatches": mismatches[0],
            "steps_replayed": cursor[0] - warmup,
            **sched,
        }
    )
    return 0


# -- bare zenoh ring (CPU floor) --------------------------------------------------------------


def bare_ring(args: argparse.Namespace) -> int:
    import resource

    size = args.size
    me = args.index
    listen = [args.listen] if args.listen else []
    connect = [args.connect] if args.connect else []
    payload = bytes(args.payload_bytes)
    received = [0]

    def on_sample(_sample: zenoh.Sample) -> None:
        received[0] += 1

    session = zenoh.open(make_config(listen=listen, connect=connect))
    try:
        pub = session.declare_publisher(
            f"{NS}/ring/{me}",
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        subs = [
            session.declare_subscriber(f"{NS}/ring/{(me + d) % size}", on_sample) for d in (-1, 1)
        ]
        loop = FixedStepLoop(0.001, spin_s=0.0, disable_gc=True)
        n_steps = round(args.seconds / 0.001)

        def step(k: int, _t: float) -> bool:
            pub.put(payload)
            # By deadline index: a fixed wall-clock span however many deadlines are missed.
            return k < n_steps - 1

        # Ready: the bench answers with t0 (integer monotonic ns) once all three are.
        _emit({"ready": True})
        line = sys.stdin.readline()
        try:
            start_ns = int(line)
        except ValueError:
            raise SystemExit(f"bare-ring: t0 on stdin must be integer ns, got {line!r}") from None
        # CPU of the whole process (Zenoh's threads included) over the loop only.
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        w0 = time.monotonic()
        received0 = received[0]
        stats = loop.run(step, start_ns=start_ns)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        wall = time.monotonic() - w0
        got = received[0] - received0
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
        pub.undeclare()
    finally:
        session.close()
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    _emit(
        {
            "index": me,
            "cpu_fraction": cpu / wall if wall > 0 else None,
            "user_s": r1.ru_utime - r0.ru_utime,
            "system_s": r1.ru_stime - r0.ru_stime,
            "wall_s": wall,
            "received_per_ms": got / (wall * 1000) if wall > 0 else None,
            "overruns": stats.overruns,
            "steps": stats.steps,
        }
    )
    return 0


# -- entry point ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.bench_workers", description=__doc__)
    sub = p.add_subparsers(dest="kind", required=True)
    r = sub.add_parser("oneway-recv")
    r.add_argument("--listen", required=True)
    s = sub.add_parser("oneway-send")
    s.add_argument("--connect", required=True)
    s.add_argument("--period", type=float, default=0.001, help="per path (s)")
    for q in (r, s):
        q.add_argument("--samples", type=int, default=5000)
        q.add_argument("--warmup", type=int, default=500)
        q.add_argument("--n", type=int, default=3)
        q.add_argument("--m", type=int, default=1)
        q.add_argument("--timeout", type=float, default=60.0)
    lp = sub.add_parser("loop")
    lp.add_argument("--recording", required=True)
    lp.add_argument("--seconds", type=float, default=10.0)
    lp.add_argument("--period", type=float, default=0.001)
    lp.add_argument("--spin", type=float, default=0.0, help="as the realtime agent processes")
    lp.add_argument("--rt-priority", type=int, default=0)
    b = sub.add_parser("bare-ring")
    b.add_argument("--index", type=int, required=True)
    b.add_argument("--size", type=int, default=3)
    b.add_argument("--listen", default="")
    b.add_argument("--connect", default="")
    b.add_argument("--seconds", type=float, default=10.0)
    b.add_argument("--payload-bytes", type=int, default=64)
    busy = sub.add_parser("busy-loop", help="spin on one core at normal priority (a load)")
    busy.add_argument("--seconds", type=float, default=3600.0)
    busy.add_argument("--cpu", type=int, default=None, help="pin to this core (default: none)")
    return p


def busy_loop(seconds: float, cpu: int | None = None) -> dict[str, Any]:
    """Spin on one core at normal priority; returns the wall and CPU seconds it used."""
    import os

    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass
    t0, c0 = time.monotonic(), time.process_time()
    deadline = t0 + seconds
    spins = 0
    while time.monotonic() < deadline:
        for _ in range(10_000):  # about a ms of pure Python between clock reads
            spins += 1
    wall = time.monotonic() - t0
    return {"wall_s": wall, "cpu_s": time.process_time() - c0, "spins": spins, "cpu": cpu}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.kind == "busy-loop":
        import signal

        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        _emit({"ready": True})
        _emit(busy_loop(args.seconds, args.cpu))
        return 0
    if args.kind == "oneway-recv":
        return oneway_recv(args)
    if args.kind == "oneway-send":
        return oneway_send(args)
    if args.kind == "loop":
        return loop_worker(args)
    return bare_ring(args)


if __name__ == "__main__":
    sys.exit(main())
