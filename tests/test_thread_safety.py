"""State shared between a Zenoh callback thread and the main thread (issue 14, item 4).

Zenoh calls subscriber callbacks on its own threads. These tests call the callbacks
from a second thread, as Zenoh does, while the main thread reads what they write,
with a tiny GIL switch interval so the two interleave inside every iteration.
"""

from __future__ import annotations

import sys
import threading

import pytest

from bus import keys
from bus.codec import encode_health
from sitl.scenario import load
from tools.cli import build_parser
from tools.run import Launcher

N_SENDERS = 3000  # distinct agent ids: every new one inserts into Launcher.health


@pytest.fixture
def fast_switching():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(old)


def _health(ident: int, k: int) -> bytes:
    counters = {"t": k * 0.001, "step": k, "meas_t": k * 0.001, "y0": 0.0, "overruns": 1}
    return encode_health(ident, k + 1, k * 0.001, "agent", counters, k)


def test_launcher_health_is_safe_against_the_callback_thread(tmp_path, fast_switching):
    """The crash of issue 14: ``on_health`` (a Zenoh thread) inserted into ``health`` while
    ``progress_text`` (the main thread) iterated it: ``dictionary changed size``."""
    args = build_parser().parse_args(["run", "paper_case1", "--out", str(tmp_path)])
    launcher = Launcher(load("paper_case1"), args)
    payloads = [(keys.agent_health(launcher.ns, i), _health(i, i)) for i in range(1, N_SENDERS + 1)]
    # Some senders first, so the main thread's iterations take long enough to be cut into.
    for key, payload in payloads[:500]:
        launcher.on_health(key, payload)
    errors: list[BaseException] = []
    done = threading.Event()

    def zenoh_thread() -> None:
        try:
            for _ in range(3):
                for key, payload in payloads:
                    launcher.on_health(key, payload)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
        finally:
            done.set()

    thread = threading.Thread(target=zenoh_thread)
    thread.start()
    try:
        while not done.is_set():
            launcher.progress_text()
            launcher.health_snapshot()
    finally:
        thread.join()
    assert not errors
    t, text = launcher.progress_text()
    assert f"({N_SENDERS}/4 agents)" in text
    assert len(launcher.health_snapshot()) == N_SENDERS
