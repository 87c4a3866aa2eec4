"""Mutual TLS + access control (bus.security, tools.certs) over real Zenoh sessions on loopback.

Topology under test is the swarm's secure one: a hub (Zenoh router, role "router") listens
on tls/127.0.0.1:<free port> with the ACL; every process is a client of it.

"Does not arrive" is shown without timing: after the forbidden messages the same sender
sends an allowed sentinel on the same link and priority; Zenoh keeps that order through the
hub, so once the sentinel is in, anything that was going to arrive before it has arrived.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus import security
from bus.security import (
    access_control,
    apply_entries,
    grants,
    link_identities,
    secure_config_entries,
    warn_if_insecure,
)
from tests import helpers
from tools import certs
from tools.certs import CertsError, make_certs

REPO = Path(__file__).resolve().parents[1]
NS = "swarm"
AGENTS = [1, 2, 3]
WAIT = 20.0  # generous upper bound on every wait; tests pass as soon as the event happens
wait_until = partial(helpers.wait_until, timeout=WAIT)
REFUSED_CONNECT_MS = 1500  # how long a refused client keeps trying before zenoh.open gives up
ALL_NAMES = [*(f"agent-{i}" for i in AGENTS), "plant", "leader", "recorder", "router"]


class Inbox:
    """Thread-safe record of (key, payload) a subscriber callback received."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> set[str]:
        with self._lock:
            return {k for k, _ in self.samples}

    def has(self, key: str, payload: bytes | None = None) -> bool:
        with self._lock:
            return any(k == key and (payload is None or p == payload) for k, p in self.samples)


# -- fixtures ------------------------------------------------------------------


@pytest.fixture(scope="module")
def certs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    make_certs(out, AGENTS)
    # Signed by the swarm's CA but named after no process: must be denied everything.
    make_certs(out, [], extra_names=("intruder",), reuse_ca=True)
    return out


@pytest.fixture(scope="module")
def other_ca_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("other-ca")
    make_certs(out, [3])  # an "agent-3" certificate from a CA the swarm does not trust
    return out


def hub_config(certs_dir: Path, endpoint: str, acl: bool = True) -> zenoh.Config:
    config = zenoh.Config()
    apply_entries(config, secure_config_entries(certs_dir, "router", NS, "router", None, AGENTS))
    if not acl:
        config.insert_json5("access_control/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return config


def client_config(
    certs_dir: Path,
    role: str,
    agent_id: int | None,
    endpoint: str,
    overrides: dict[str, object] | None = None,
) -> zenoh.Config:
    name = security.process_name(role, agent_id)
    config = zenoh.Config()
    apply_entries(config, secure_config_entries(certs_dir, name, NS, role, agent_id, AGENTS))
    apply_entries(config, {"connect/endpoints": [endpoint], **(overrides or {})})
    return config


def open_hub(certs_dir: Path, acl: bool = True) -> tuple[zenoh.Session, str]:
    for _ in range(5):  # the free port may be taken between probe and bind
        endpoint = helpers.free_endpoint("tls")
        try:
            return zenoh.open(hub_config(certs_dir, endpoint, acl)), endpoint
        except zenoh.ZError:
            continue
    raise RuntimeError("no free port for the hub")


@pytest.fixture(scope="module")
def hub(certs_dir: Path) -> Iterator[tuple[zenoh.Session, str]]:
    zenoh.init_log_from_env_or("error")
    session, endpoint = open_hub(certs_dir)
    try:
        yield session, endpoint
    finally:
        session.close()


def open_client(certs_dir: Path, role: str, agent_id: int | None, endpoint: str) -> zenoh.Session:
    return zenoh.open(client_config(certs_dir, role, agent_id, endpoint))


def warm_up(sender: zenoh.Session, key: str, inboxes: list[Inbox]) -> None:
    """Put on ``key`` until every inbox has seen it: subscriptions have reached the hub."""
    k = 0

    def seen() -> bool:
        nonlocal k
        if all(box.has(key) for box in inboxes):
            return True
        sender.put(key, b"warmup-%d" % k)
        k += 1
        return False

    assert wait_until(seen), f"{key} never reached the subscribers through the hub"


# -- certificates --------------------------------------------------------------


def _load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_every_certificate_is_signed_by_the_ca_with_its_name_san_and_usages(certs_dir: Path):
    ca = _load(certs_dir / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    assert stat.S_IMODE((certs_dir / "ca.key").stat().st_mode) == 0o600
    for name in ALL_NAMES:
        cert = _load(certs_dir / f"{name}.pem")
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {name, "localhost"}
        assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.digital_signature
        key_path = certs_dir / f"{name}.key"
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        pem = key_path.read_bytes()
        assert pem.startswith(b"-----BEGIN PRIVATE KEY-----")  # PKCS#8, which zenoh reads
        key = serialization.load_pem_private_key(pem, password=None)
        assert key.public_key() == cert.public_key()


def test_an_existing_ca_is_kept_unless_forced_and_can_sign_renewals(tmp_path: Path):
    make_certs(tmp_path, [1])
    first_ca = (tmp_path / "ca.pem").read_bytes()
    with pytest.raises(CertsError, match="already exists"):
        make_certs(tmp_path, [1])
    assert (tmp_path / "ca.pem").read_bytes() == first_ca

    old_leaf = (tmp_path / "agent-1.pem").read_bytes()
    paths = make_certs(tmp_path, [1, 5], extra_names=(), reuse_ca=True)
    assert tmp_path / "ca.pem" not in paths
    assert (tmp_path / "ca.pem").read_bytes() == first_ca
    assert (tmp_path / "agent-1.pem").read_bytes() != old_leaf
    _load(tmp_path / "agent-5.pem").verify_directly_issued_by(_load(tmp_path / "ca.pem"))

    make_certs(tmp_path, [1], force=True)
    assert (tmp_path / "ca.pem").read_bytes() != first_ca


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"agents": [0]}, "agent ids"),
        ({"agents": [True]}, "agent ids"),
        ({"agents": [1], "extra_names": ("Plant",)}, "bad process name"),
        ({"agents": [1], "extra_names": ("ca",)}, "bad process name"),
        ({"agents": [1], "extra_names": ("agent-1",)}, "duplicate"),
        ({"agents": [1], "days": 0}, "days"),
        ({"agents": [1], "reuse_ca": True}, "no CA"),
        ({"agents": [1], "reuse_ca": True, "force": True}, "exclude"),
    ],
)
def test_make_certs_rejects_bad_requests_clearly(tmp_path: Path, kwargs: dict, message: str):
    with pytest.raises(CertsError, match=message):
        make_certs(tmp_path / "out", **kwargs)
    assert not (tmp_path / "out" / "ca.pem").exists()


def test_cli_makes_certs_then_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture):
    out = tmp_path / "c"
    assert certs.main([str(out), "--agents", "1-2,4", "--hosts", "localhost,10.0.0.7"]) == 0
    for name in ("agent-1", "agent-2", "agent-4", "plant", "leader", "recorder", "router"):
        assert (out / f"{name}.pem").is_file() and (out / f"{name}.key").is_file()
    san = _load(out / "plant.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert [str(ip) for ip in san.value.get_values_for_type(x509.IPAddress)] == ["10.0.0.7"]
    capsys.readouterr()
    assert certs.main([str(out), "--agents", "1"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert certs.main([str(out), "--agents", "3", "--reuse-ca"]) == 0
    assert (out / "agent-3.pem").is_file()
    with pytest.raises(SystemExit):
        certs.main([str(out), "--agents", "x"])


def test_add_parser_registers_a_certs_subcommand(tmp_path: Path):
    import argparse

    parser = argparse.ArgumentParser(prog="swarm")
    certs.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["certs", str(tmp_path / "d"), "--agents", "1,2"])
    assert args.agents == [1, 2]
    assert args.func(args) == 0
    assert (tmp_path / "d" / "agent-2.pem").is_file()


# -- config entries ------------------------------------------------------------


def test_client_entries_are_tls_only_mutual_and_listen_nowhere(certs_dir: Path):
    entries = secure_config_entries(certs_dir, "agent-3", NS, "agent", 3, AGENTS)
    tls = "transport/link/tls"
    assert entries["mode"] == "client"
    assert entries["transport/link/protocols"] == ["tls"]
    assert entries[f"{tls}/enable_mtls"] is True
    assert entries["listen/endpoints"] == []
    assert "access_control" not in entries  # enforced by the hub only
    assert Path(entries[f"{tls}/connect_certificate"]).name == "agent-3.pem"
    assert Path(entries[f"{tls}/connect_private_key"]).name == "agent-3.key"
    assert Path(entries[f"{tls}/root_ca_certificate"]).name == "ca.pem"
    config = apply_entries(zenoh.Config(), entries)  # every key exists in zenoh 1.x
    assert json.loads(config.get_json(f"{tls}/enable_mtls")) is True


def test_hub_acl_denies_by_default_and_names_every_process(certs_dir: Path):
    entries = secure_config_entries(certs_dir, "router", NS, "router", None, AGENTS)
    assert entries["mode"] == "router"
    acl = entries["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    names = {cn for s in acl["subjects"] for cn in s["cert_common_names"]}
    assert names == {"agent-1", "agent-2", "agent-3", "plant", "leader", "recorder", "viewer"}
    rule_ids = {r["id"] for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rule_ids and set(policy["subjects"]) <= subject_ids
    for rule in acl["rules"]:
        assert rule["permission"] == "allow"
        assert all(k.startswith(f"{NS}/") for k in rule["key_exprs"])
    apply_entries(zenoh.Config(), entries)


def test_grants_follow_the_data_flow():
    agent = grants(NS, "agent", 3)
    assert agent.puts == ("swarm/agent/3/**", "swarm/plant/3/cmd")
    assert set(agent.subs) == {"swarm/agent/*/state", "swarm/leader/ref", "swarm/plant/3/meas"}
    assert agent.token == "swarm/alive/agent/3"
    assert grants(NS, "leader").puts[0] == "swarm/leader/ref"
    assert grants(NS, "recorder").subs == ("swarm/**",)
    assert "swarm/plant/*/cmd" in grants(NS, "plant").subs
    assert access_control(NS, [2, 1, 2])["subjects"][0]["cert_common_names"] == ["agent-1"]


def test_entries_reject_a_bad_setup_at_startup(certs_dir: Path, tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="swarm certs"):
        secure_config_entries(tmp_path, "agent-3", NS, "agent", 3, AGENTS)
    with pytest.raises(ValueError, match="must use certificate"):
        secure_config_entries(certs_dir, "agent-2", NS, "agent", 3, AGENTS)
    with pytest.raises(ValueError, match="not in the swarm"):
        secure_config_entries(certs_dir, "agent-3", NS, "agent", 3, [1, 2])
    with pytest.raises(ValueError, match="unknown role"):
        secure_config_entries(certs_dir, "pilot", NS, "pilot", None, AGENTS)
    with pytest.raises(ValueError):
        secure_config_entries(certs_dir, "agent-3", "bad/*/ns", "agent", 3, AGENTS)


@pytest.mark.parametrize(
    "listen, exposed",
    [
        ([], False),
        (["tcp/127.0.0.1:7447"], False),
        (["tcp/localhost:7447", "tcp/[::1]:7447#iface=lo"], False),
        (["unixsock-stream//tmp/swarm.sock"], False),
        (["tcp/0.0.0.0:7447"], True),
        (["tcp/[::]:7447"], True),
        (["tcp/127.0.0.1:1", "udp/192.168.1.20:7447"], True),
        (["tcp/drone-3.local:7447"], True),
    ],
)
def test_warn_if_insecure_only_beyond_loopback(listen: list[str], exposed: bool):
    warning = warn_if_insecure(listen)
    assert (warning is not None) is exposed
    if exposed:
        assert listen[-1] in warning and "--secure" in warning


# -- live: authentication ------------------------------------------------------


def test_a_process_is_known_to_the_hub_by_its_certificate_name(certs_dir: Path, hub):
    hub_session, endpoint = hub
    with open_client(certs_dir, "agent", 3, endpoint) as agent3:
        assert link_identities(agent3) == ["router"]
        zid = str(agent3.info.zid())
        links = {str(link.zid): link.auth_identifier for link in hub_session.info.links()}
        assert links[zid] == "agent-3"


def _refused(config: zenoh.Config) -> bool:
    config.insert_json5("connect/timeout_ms", str(REFUSED_CONNECT_MS))
    try:
        session = zenoh.open(config)
    except zenoh.ZError:
        return True
    session.close()
    return False


def test_the_hub_refuses_certificates_of_another_ca_no_certificate_and_plain_tcp(
    certs_dir: Path, other_ca_dir: Path, hub
):
    hub_session, endpoint = hub
    before = len(hub_session.info.links())
    # Trusts the swarm's CA (so it accepts the hub) but presents a foreign "agent-3".
    foreign = client_config(certs_dir, "agent", 3, endpoint)
    apply_entries(
        foreign,
        {
            "transport/link/tls/connect_certificate": str(other_ca_dir / "agent-3.pem"),
            "transport/link/tls/connect_private_key": str(other_ca_dir / "agent-3.key"),
        },
    )
    assert _refused(foreign)
    no_cert = zenoh.Config()
    apply_entries(
        no_cert,
        {
            "mode": "client",
            "connect/endpoints": [endpoint],
            "scouting/multicast/enabled": False,
            "transport/link/tls/root_ca_certificate": str(certs_dir / "ca.pem"),
        },
    )
    assert _refused(no_cert)
    plain = zenoh.Config()
    apply_entries(
        plain,
        {
            "mode": "client",
            "connect/endpoints": [endpoint.replace("tls/", "tcp/")],
            "scouting/multicast/enabled": False,
        },
    )
    assert _refused(plain)
    assert len(hub_session.info.links()) == before
    # The same config with the genuine agent-3 certificate gets in.
    with open_client(certs_dir, "agent", 3, endpoint) as agent3:
        assert link_identities(agent3) == ["router"]


# -- live: access control ------------------------------------------------------

FORBIDDEN_FOR_AGENT3 = [
    "swarm/agent/2/state",
    "swarm/leader/ref",
    "swarm/agent/2/health",
    "swarm/plant/2/cmd",
    "swarm/plant/3/meas",
]


def _impersonation_round(certs_dir: Path, endpoint: str) -> tuple[Inbox, Inbox]:
    """agent-3 puts on others' keys, then a sentinel on its own; returns what arrived."""
    recorder_box, agent2_box = Inbox(), Inbox()
    with (
        open_client(certs_dir, "recorder", None, endpoint) as recorder,
        open_client(certs_dir, "agent", 2, endpoint) as agent2,
        open_client(certs_dir, "agent", 3, endpoint) as agent3,
    ):
        recorder.declare_subscriber("swarm/**", recorder_box)
        agent2.declare_subscriber("swarm/agent/*/state", agent2_box)
        agent2.declare_subscriber("swarm/leader/ref", agent2_box)
        warm_up(agent3, "swarm/agent/3/state", [recorder_box, agent2_box])
        for key in FORBIDDEN_FOR_AGENT3:
            agent3.put(key, b"forged")
        agent3.put("swarm/agent/3/state", b"sentinel")
        assert wait_until(lambda: recorder_box.has("swarm/agent/3/state", b"sentinel"))
        assert wait_until(lambda: agent2_box.has("swarm/agent/3/state", b"sentinel"))
    return recorder_box, agent2_box


def test_agent3_may_put_on_its_own_keys_but_not_on_anyone_elses(certs_dir: Path, hub):
    _, endpoint = hub
    recorder_box, agent2_box = _impersonation_round(certs_dir, endpoint)
    assert recorder_box.keys().isdisjoint(FORBIDDEN_FOR_AGENT3)
    assert agent2_box.keys() == {"swarm/agent/3/state"}


def test_without_the_acl_the_same_forged_puts_do_arrive(certs_dir: Path):
    # Control for the test above: it is the hub's ACL that stops them, not the test's setup.
    hub_session, endpoint = open_hub(certs_dir, acl=False)
    with hub_session:
        recorder_box, agent2_box = _impersonation_round(certs_dir, endpoint)
    assert set(FORBIDDEN_FOR_AGENT3) <= recorder_box.keys()
    assert {"swarm/agent/2/state", "swarm/leader/ref"} <= agent2_box.keys()


def test_legitimate_traffic_of_every_role_flows_in_the_same_swarm(certs_dir: Path, hub):
    _, endpoint = hub
    agent2_box, plant_box, agent3_box, recorder_box = Inbox(), Inbox(), Inbox(), Inbox()
    with (
        open_client(certs_dir, "plant", None, endpoint) as plant,
        open_client(certs_dir, "leader", None, endpoint) as leader,
        open_client(certs_dir, "recorder", None, endpoint) as recorder,
        open_client(certs_dir, "agent", 2, endpoint) as agent2,
        open_client(certs_dir, "agent", 3, endpoint) as agent3,
    ):
        recorder.declare_subscriber("swarm/**", recorder_box)
        agent2.declare_subscriber("swarm/leader/ref", agent2_box)
        agent2.declare_subscriber("swarm/agent/3/state", agent2_box)  # one neighbour only
        plant.declare_subscriber("swarm/plant/*/cmd", plant_box)
        # agent-3 even asks for everything: it must still get only its own measurement.
        agent3.declare_subscriber("swarm/**", agent3_box)
        agent3.declare_subscriber("swarm/plant/3/meas", agent3_box)
        warm_up(leader, "swarm/leader/ref", [agent2_box, recorder_box])
        warm_up(agent3, "swarm/plant/3/cmd", [plant_box, recorder_box])
        warm_up(agent3, "swarm/agent/3/state", [agent2_box])
        plant.put("swarm/plant/1/meas", b"not for agent-3")
        plant.put("swarm/plant/2/meas", b"not for agent-3")
        warm_up(plant, "swarm/plant/3/meas", [agent3_box, recorder_box])
        assert recorder_box.has("swarm/plant/1/meas")
        # Its own puts reach its own subscriber inside its session, without the hub.
        own = {"swarm/agent/3/state", "swarm/plant/3/cmd"}
        assert agent3_box.keys() - own == {"swarm/plant/3/meas"}


def test_liveliness_tokens_work_but_only_on_a_process_own_key(certs_dir: Path, hub):
    _, endpoint = hub
    events: list[tuple[str, str]] = []
    with (
        open_client(certs_dir, "recorder", None, endpoint) as recorder,
        open_client(certs_dir, "plant", None, endpoint) as plant,
        open_client(certs_dir, "agent", 3, endpoint) as agent3,
    ):
        recorder.liveliness().declare_subscriber(
            "swarm/alive/**", lambda s: events.append((str(s.kind), str(s.key_expr))), history=True
        )
        forged = agent3.liveliness().declare_token("swarm/alive/agent/2")
        own = agent3.liveliness().declare_token("swarm/alive/agent/3")
        plant_token = plant.liveliness().declare_token("swarm/alive/plant/0")

        def alive() -> set[str]:
            replies = recorder.liveliness().get("swarm/alive/**", timeout=2.0)
            return {str(r.ok.key_expr) for r in replies if r.ok is not None}

        assert wait_until(lambda: {"swarm/alive/agent/3", "swarm/alive/plant/0"} <= alive())
        assert "swarm/alive/agent/2" not in alive()
        own.undeclare()
        assert wait_until(lambda: "swarm/alive/agent/3" not in alive())
        assert wait_until(lambda: ("SampleKind.DELETE", "swarm/alive/agent/3") in events)
        assert not any(key == "swarm/alive/agent/2" for _, key in events)
        forged.undeclare()
        plant_token.undeclare()


def test_a_ca_signed_certificate_with_an_unknown_name_gets_nothing(certs_dir: Path, hub):
    hub_session, endpoint = hub
    intruder_box, recorder_box = Inbox(), Inbox()
    overrides = {
        "transport/link/tls/connect_certificate": str(certs_dir / "intruder.pem"),
        "transport/link/tls/connect_private_key": str(certs_dir / "intruder.key"),
    }
    with (
        zenoh.open(client_config(certs_dir, "leader", None, endpoint, overrides)) as intruder,
        open_client(certs_dir, "recorder", None, endpoint) as recorder,
        open_client(certs_dir, "agent", 3, endpoint) as agent3,
    ):
        links = {str(link.zid): link.auth_identifier for link in hub_session.info.links()}
        assert links[str(intruder.info.zid())] == "intruder"  # TLS accepted it...
        intruder.declare_subscriber("swarm/agent/**", intruder_box)
        recorder.declare_subscriber("swarm/**", recorder_box)
        warm_up(agent3, "swarm/agent/3/state", [recorder_box])
        intruder.put("swarm/leader/ref", b"forged")  # ...the ACL gives it nothing
        agent3.put("swarm/agent/3/state", b"sentinel")
        assert wait_until(lambda: recorder_box.has("swarm/agent/3/state", b"sentinel"))
        # Different links, so no ordering argument here: the intruder's inbox must stay
        # empty while the recorder received the whole warm-up.
        assert intruder_box.keys() == set()
        assert not recorder_box.has("swarm/leader/ref")


AGENT_SCRIPT = """
import json, sys
import zenoh
from bus.security import apply_entries, secure_config_entries
certs, endpoint = sys.argv[1], sys.argv[2]
config = apply_entries(zenoh.Config(), secure_config_entries(certs, "agent-3", "swarm", "agent", 3,
                                                            [1, 2, 3]))
config.insert_json5("connect/endpoints", json.dumps([endpoint]))
with zenoh.open(config) as session:
    for line in sys.stdin:
        session.put(line.split()[0], b"from-process")
        print("ok", flush=True)
"""


def test_an_agent_in_its_own_process_is_held_to_its_keys(certs_dir: Path, hub):
    _, endpoint = hub
    box = Inbox()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with open_client(certs_dir, "recorder", None, endpoint) as recorder:
        recorder.declare_subscriber("swarm/**", box)
        proc = subprocess.Popen(
            [sys.executable, "-c", AGENT_SCRIPT, str(certs_dir), endpoint],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        with helpers.reaped(proc):

            def put(key: str) -> bool:
                proc.stdin.write(key + "\n")
                proc.stdin.flush()
                return proc.stdout.readline().strip() == "ok"

            def arrived_or_put_again() -> bool:
                return box.has("swarm/agent/3/state") or not put("swarm/agent/3/state")

            assert wait_until(arrived_or_put_again) and box.has("swarm/agent/3/state")
            put("swarm/agent/1/state")
            put("swarm/agent/3/health")
            assert wait_until(lambda: box.has("swarm/agent/3/health"))
            assert not box.has("swarm/agent/1/state")
            proc.stdin.close()
            assert proc.wait(timeout=WAIT) == 0
