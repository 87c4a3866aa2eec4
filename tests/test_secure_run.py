"""swarm run --secure: the launcher is the mTLS hub with the ACL, every part a client."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bus import keys
from bus.codec import Decoder, encode_health, encode_ref, encode_state
from bus.messages import SeqCounter
from bus.security import apply_entries, link_identities, process_name, secure_config_entries
from sitl.scenario import load
from sitl.simulator import InProcessSimulator
from tests.helpers import (
    AGENTS,
    WAIT,
    assert_same_numbers,
    free_endpoint,
    reaped,
    sets,
    short,
    swarm,
    wait_done,
)
from tools.certs import make_certs
from tools.cli import build_parser
from tools.record import iter_recording
from tools.run import Launcher

REFUSED_CONNECT_MS = 1500
FORGED = 12345.0  # a value no honest message of paper case 1 carries


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    make_certs(out, AGENTS)
    return out


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("other-ca")
    make_certs(out, [3])  # an "agent-3" from a CA the swarm does not trust
    return out


def client_config(certs: Path, role: str, agent_id: int | None, endpoint: str) -> zenoh.Config:
    entries = secure_config_entries(
        certs, process_name(role, agent_id), "swarm", role, agent_id, AGENTS
    )
    config = zenoh.Config()
    apply_entries(config, entries)
    apply_entries(config, {"connect/endpoints": [endpoint]})
    return config


def open_when_up(config_of, proc: subprocess.Popen) -> zenoh.Session:
    """Open a session once the hub listens (the launcher takes a moment to start)."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline and proc.poll() is None:
        config = config_of()
        config.insert_json5("connect/timeout_ms", "500")
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            time.sleep(0.1)
    raise AssertionError("the hub never accepted a genuine certificate")


def refused(config: zenoh.Config) -> bool:
    config.insert_json5("connect/timeout_ms", str(REFUSED_CONNECT_MS))
    try:
        session = zenoh.open(config)
    except zenoh.ZError:
        return True
    session.close()
    return False


class Seen:
    """What a recorder-certified observer received: (key, payload)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def on(self, key: str) -> list[bytes]:
        with self.lock:
            return [p for k, p in self.samples if k == key]


def forge(intruder: zenoh.Session, stop: threading.Event, sent: list[int]) -> None:
    """agent-3 speaks for agent 2 and for the leader, with messages that would be accepted."""
    seq = SeqCounter(time.time_ns() // 1000 + 10**9)  # ahead of every honest seq
    garbage = b"\xc1 forged"
    while not stop.is_set():
        for step in range(0, 1000, 3):  # across the run's steps, over and over
            t = step * 0.001
            s = seq.next()
            intruder.put("swarm/agent/2/state", encode_state(2, s, t, step, [FORGED] * 3, [0.0]))
            intruder.put("swarm/leader/ref", encode_ref(s, t, step, [FORGED] * 4))
            intruder.put("swarm/agent/2/state", garbage)
            intruder.put("swarm/leader/ref", garbage)
            sent[0] += 4
            if stop.is_set():
                return
        # Its own key is allowed: proof that the intruder was connected all along.
        intruder.put("swarm/agent/3/health", encode_health(3, seq.next(), 0.0, "agent", {"x": 1}))
        stop.wait(0.02)


class Forging:
    """``forge`` on its own thread for the ``with`` block; ``sent`` counts its puts."""

    def __init__(self, session: zenoh.Session) -> None:
        self.stop = threading.Event()
        self.sent = [0]
        self.thread = threading.Thread(
            target=forge, args=(session, self.stop, self.sent), daemon=True
        )

    def __enter__(self) -> Forging:
        self.thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop.set()
        self.thread.join(WAIT)


def test_secure_swarm_refuses_outsiders_and_holds_agent3_to_its_keys(
    tmp_path: Path, certs: Path, other_ca: Path
):
    endpoint = free_endpoint("tls")
    overrides = short(1.0)
    proc = swarm(
        "run", "paper_case1", "--out", str(tmp_path), "--secure", str(certs), "--listen",
        endpoint, "--no-record", "--quiet", *sets(overrides),
    )  # fmt: skip
    seen = Seen()
    with reaped(proc):
        observer = open_when_up(lambda: client_config(certs, "recorder", None, endpoint), proc)
        with observer:
            observer.declare_subscriber("swarm/**", seen)
            intruder = zenoh.open(client_config(certs, "agent", 3, endpoint))
            with intruder, Forging(intruder) as forging:
                assert link_identities(intruder) == ["router"]
                # Outsiders: no certificate, or an "agent-3" signed by another CA: no link.
                no_cert = zenoh.Config()
                apply_entries(
                    no_cert,
                    {
                        "mode": "client",
                        "connect/endpoints": [endpoint],
                        "scouting/multicast/enabled": False,
                        "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
                    },
                )
                assert refused(no_cert)
                foreign = client_config(certs, "agent", 3, endpoint)
                apply_entries(
                    foreign,
                    {
                        "transport/link/tls/connect_certificate": str(other_ca / "agent-3.pem"),
                        "transport/link/tls/connect_private_key": str(other_ca / "agent-3.key"),
                    },
                )
                assert refused(foreign)
                _, err = wait_done(proc)
    assert proc.returncode == 0, err
    assert forging.sent[0] > 0
    # The observer heard the swarm (real states of agent 2, the leader's refs) and the
    # intruder on its own key, but none of the forged messages.
    real_states = seen.on("swarm/agent/2/state")
    assert len(real_states) >= 1000
    assert seen.on("swarm/leader/ref")
    assert seen.on("swarm/agent/3/health")
    decoder = Decoder(3, 1)
    states = [decoder.decode_state(p, 2) for p in real_states]
    refs = [decoder.decode_ref(p) for p in seen.on("swarm/leader/ref")]
    assert all(s is not None and FORGED not in s.x for s in states)
    assert all(r is not None and FORGED not in r.y for r in refs)
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert got["secure"] is True
    # Nothing forged reached an agent (not even to be rejected), and the numbers are exactly
    # those of the in-process simulator. Only a genuine leader ref re-sent through the hub in
    # a stall may come in after its step: stale, counted, harmless (forged ones would show as
    # far-ahead seqs or garbage, and an accepted one would change the numbers).
    assert rejection_reasons(got) <= {"rejected_leader_stale_seq"}
    assert_same_numbers(got, InProcessSimulator(load("paper_case1", overrides)).run().metrics)


def rejection_reasons(metrics: dict) -> set[str]:
    """Every ``rejected_*`` reason that some agent counted at least once."""
    return {
        k
        for c in metrics["per_agent"].values()
        for k, v in c.items()
        if k.startswith("rejected_") and k != "rejected_messages" and v
    }


def test_secure_run_records_every_agent_and_a_recorder_certificate_puts_nothing(
    tmp_path: Path, certs: Path
):
    endpoint = free_endpoint("tls")
    overrides = short(1.0)
    proc = swarm(
        "run", "paper_case1", "--out", str(tmp_path), "--secure", str(certs), "--listen",
        endpoint, "--quiet", *sets(overrides),
    )  # fmt: skip
    with reaped(proc):
        # A second holder of the recorder's certificate tries to speak for agent 2 and the
        # leader: the hub lets a recorder read everything and put nothing.
        rogue = open_when_up(lambda: client_config(certs, "recorder", None, endpoint), proc)
        with rogue, Forging(rogue) as forging:
            assert link_identities(rogue) == ["router"]
            _, err = wait_done(proc)
    assert proc.returncode == 0, err
    assert "not recording" not in err
    assert forging.sent[0] > 0
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert got["secure"] is True and got["recorded"] is True
    assert any(p["role"] == "recorder" and p["exit_code"] == 0 for p in got["processes"])
    record = json.loads((tmp_path / "record.json").read_text())
    assert record["secure"] is True and record["rejected"] == 0
    states: dict[str, list[dict]] = {}
    for topic, _log_time, msg in iter_recording(tmp_path / "run.mcap"):
        if topic.endswith("/state"):
            states.setdefault(topic, []).append(msg)
    # Every agent's state channel, the run's steps (decimate 1), none forged. Not every
    # step: on loaded cores the hub drops an odd sample on its link to the recorder (0-6 of
    # 1000 per agent measured; lockstep agents re-send what they miss, the recorder cannot).
    assert sorted(states) == [f"swarm/agent/{i}/state" for i in AGENTS]
    for topic, msgs in states.items():
        missing = set(range(got["steps"])) - {m["step"] for m in msgs}
        assert len(missing) < 0.1 * got["steps"], (topic, sorted(missing)[:10])
    assert all(FORGED not in m["x"] for msgs in states.values() for m in msgs)
    # Nothing the rogue put reached an agent: no garbage or far-ahead seq was rejected (a
    # forged message accepted would change the numbers, which are the in-process ones). A
    # genuine leader ref re-sent in a stall may come in late: stale, counted, harmless.
    assert rejection_reasons(got) <= {"rejected_leader_stale_seq"}
    assert_same_numbers(got, InProcessSimulator(load("paper_case1", overrides)).run().metrics)


def test_secure_run_needs_a_tls_endpoint(tmp_path: Path, certs: Path):
    proc = swarm(
        "run", "paper_case1", "--out", str(tmp_path), "--secure", str(certs), "--listen",
        "tcp/127.0.0.1:7447", "--no-record", "--quiet",
    )  # fmt: skip
    _, err = wait_done(proc)
    assert proc.returncode == 2
    assert "--secure needs a tls/HOST:PORT" in err


def test_a_part_without_its_certificate_exits_naming_the_file(tmp_path: Path, certs: Path):
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "ca.pem").write_bytes((certs / "ca.pem").read_bytes())
    proc = swarm(
        "agent", "paper_case1", "--id", "3", "--secure", str(partial), "--connect",
        free_endpoint("tls"),
    )  # fmt: skip
    _, err = wait_done(proc)
    assert proc.returncode == 2
    assert "agent-3.pem not found" in err


def test_insecure_launcher_warns_when_listening_beyond_loopback(tmp_path: Path, capsys):
    args = build_parser().parse_args(["run", "paper_case1", "--out", str(tmp_path)])
    launcher = Launcher(load("paper_case1"), args)
    launcher.hub_config("tcp/0.0.0.0:7447")  # builds the config only: nothing listens
    assert "WARNING: listening on tcp/0.0.0.0:7447 without --secure" in capsys.readouterr().err
    launcher.hub_config("tcp/127.0.0.1:7447")
    assert capsys.readouterr().err == ""


def test_secure_hub_holds_the_acl_and_lets_the_lockstep_leader_read_its_tick(
    tmp_path: Path, certs: Path
):
    args = build_parser().parse_args(
        ["run", "paper_case1", "--out", str(tmp_path), "--secure", str(certs)]
    )
    launcher = Launcher(load("paper_case1"), args)
    config = json.loads(str(launcher.hub_config("tls/127.0.0.1:7447")))
    assert config["mode"] == "router"
    acl = config["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    leader = next(p for p in acl["policies"] if p["id"] == "leader-policy")
    assert "leader-tick-sub" in leader["rules"]
    tick = next(r for r in acl["rules"] if r["id"] == "leader-tick-sub")
    assert tick["key_exprs"] == [keys.plant_meas("swarm", 1)]
