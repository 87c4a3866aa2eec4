"""Zenoh mutual TLS and per-process access control for a swarm (`--secure DIR`).

Topology (see docs/security.md): one hub, a Zenoh *router* (the launcher's own session,
role ``"router"``), listens on ``tls/HOST:PORT``; every other process is a Zenoh *client*
that connects only to it. Clients never link to each other, so every message crosses
the hub, and the hub's access control is the single place where rules are enforced.
Each link is TLS 1.3 with both ends presenting a certificate from the swarm CA
(``swarm certs``); the hub matches the client's certificate common name ("agent-3",
"plant", ...) to a subject and allows only that process's own traffic:

* ingress ``put``: the keys the process publishes;
* ingress ``declare_subscriber`` and egress ``put``: the keys it may read;
* ingress ``liveliness_token``: its own ``<ns>/alive/<role>/<id>`` token;
* egress ``declare_subscriber`` on ``<ns>/**`` (a publisher learns it has subscribers,
  Zenoh's write-side filtering) and liveliness watching of ``<ns>/alive/**`` for all.

Everything else (queries, replies, deletes, other keys, the admin space) is denied.
"""

from __future__ import annotations

import ipaddress
import json
from dataclasses import dataclass
from pathlib import Path

import zenoh

from bus import keys
from bus.messages import ROLES as PROCESS_ROLES

HUB_ROLE = "router"
ROLES = (*PROCESS_ROLES, HUB_ROLE)
CA_FILE = "ca.pem"


@dataclass(frozen=True)
class Grants:
    """Key expressions one process may publish on and read from, and its liveliness token."""

    puts: tuple[str, ...]
    subs: tuple[str, ...]
    token: str


def process_name(role: str, agent_id: int | None = None) -> str:
    """Certificate common name / file stem of a process: "agent-3", "plant", "router"."""
    if role == "agent":
        if agent_id is None or agent_id < 1:
            raise ValueError("an agent needs an id >= 1")
        return f"agent-{agent_id}"
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
    return role


def liveliness_key(ns: str, role: str, agent_id: int | None = None) -> str:
    """The liveliness key expression a process may declare its token on.

    ``ns/alive/agent/<id>`` for an agent (``bus.keys.liveliness``); ``ns/alive/<role>/*``
    for the other roles, one process each, whatever id they use.
    """
    if role == "agent":
        process_name(role, agent_id)  # validates the id
        return keys.liveliness(ns, role, agent_id)
    process_name(role)
    return f"{keys.validate_ns(ns)}/alive/{role}/*"


def health_key(ns: str, role: str, agent_id: int | None = None) -> str:
    """Where a process publishes its health: "swarm/agent/3/health", "swarm/plant/health"."""
    if role == "agent":
        return keys.agent_health(ns, agent_id)
    process_name(role)
    return f"{keys.validate_ns(ns)}/{role}/health"


def grants(ns: str, role: str, agent_id: int | None = None) -> Grants:
    """What a process of ``role`` may publish and subscribe to under namespace ``ns``."""
    ns = keys.validate_ns(ns)
    token = liveliness_key(ns, role, agent_id)
    health = health_key(ns, role, agent_id)
    if role == "agent":
        return Grants(
            puts=(f"{ns}/agent/{agent_id}/**", keys.plant_cmd(ns, agent_id)),
            subs=(keys.all_agent_states(ns), keys.leader_ref(ns), keys.plant_meas(ns, agent_id)),
            token=token,
        )
    if role == "plant":
        return Grants(
            puts=(keys.all_plant_meas(ns), health), subs=(keys.all_plant_cmds(ns),), token=token
        )
    if role == "leader":
        return Grants(puts=(keys.leader_ref(ns), health), subs=(), token=token)
    if role in ("recorder", "viewer"):
        # It only listens: a recorder's or a viewer's certificate cannot command or
        # impersonate anything.
        return Grants(puts=(), subs=(keys.everything(ns),), token=token)
    if role == HUB_ROLE:
        # The hub's own session is local to the router and not filtered by its ACL.
        return Grants(puts=(), subs=(), token=token)
    raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")


def _rule(rule_id: str, flows: list[str], messages: list[str], key_exprs: tuple[str, ...]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": list(key_exprs),
    }


def access_control(ns: str, all_agent_ids: list[int]) -> dict:
    """The hub's ``access_control`` section: default deny, one subject per process."""
    processes: list[tuple[str, int | None]] = [("agent", i) for i in sorted(set(all_agent_ids))]
    processes += [(r, None) for r in PROCESS_ROLES if r != "agent"]
    rules: list[dict] = [
        # Anyone may watch who is alive, and learn that a key it publishes has readers.
        _rule(
            "alive-watch-in",
            ["ingress"],
            ["declare_liveliness_subscriber", "liveliness_query"],
            (keys.all_liveliness(ns),),
        ),
        _rule("alive-watch-out", ["egress"], ["liveliness_token"], (keys.all_liveliness(ns),)),
        _rule("matching-out", ["egress"], ["declare_subscriber"], (keys.everything(ns),)),
    ]
    subjects: list[dict] = []
    policies: list[dict] = []
    for role, agent_id in processes:
        name = process_name(role, agent_id)
        g = grants(ns, role, agent_id)
        own = [
            _rule(f"{name}-token", ["ingress"], ["liveliness_token"], (g.token,)),
        ]
        if g.puts:
            own.append(_rule(f"{name}-put", ["ingress"], ["put"], g.puts))
        if g.subs:
            own.append(_rule(f"{name}-sub", ["ingress"], ["declare_subscriber"], g.subs))
            own.append(_rule(f"{name}-recv", ["egress"], ["put"], g.subs))
        rules += own
        subjects.append({"id": f"{name}-cn", "cert_common_names": [name]})
        policies.append(
            {
                "id": f"{name}-policy",
                "subjects": [f"{name}-cn"],
                "rules": ["alive-watch-in", "alive-watch-out", "matching-out"]
                + [r["id"] for r in own],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def secure_config_entries(
    certs_dir: Path,
    name: str,
    ns: str,
    role: str,
    agent_id: int | None,
    all_agent_ids: list[int],
) -> dict[str, object]:
    """JSON5 key paths -> values to insert into a zenoh.Config for process ``name``.

    Every process gets TLS-only links with mutual authentication (its own certificate for
    listening and connecting, the swarm CA as the only trust anchor for client
    certificates) and no scouting. The hub (``role == "router"``) becomes a Zenoh router
    enforcing :func:`access_control`; every other role becomes a client of the hub. The
    caller still sets the endpoints: ``listen`` = ``tls/HOST:PORT`` on the hub, ``connect``
    = the same on the others. Raises ValueError / FileNotFoundError on a bad setup.
    """
    certs_dir = Path(certs_dir)
    keys.validate_ns(ns)
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
    if role == "agent" and agent_id not in all_agent_ids:
        raise ValueError(f"agent id {agent_id} is not in the swarm's agents {all_agent_ids}")
    expected = process_name(role, agent_id)
    if name != expected:
        # The hub's rules know each process by this name: any other name would be denied.
        raise ValueError(
            f"process {role} {agent_id} must use certificate {expected!r}, not {name!r}"
        )
    ca, cert, key = certs_dir / CA_FILE, certs_dir / f"{name}.pem", certs_dir / f"{name}.key"
    for path in (ca, cert, key):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found; make it with `swarm certs {certs_dir}`")
    tls = "transport/link/tls"
    entries: dict[str, object] = {
        "mode": "router" if role == HUB_ROLE else "client",
        "transport/link/protocols": ["tls"],
        f"{tls}/root_ca_certificate": str(ca.resolve()),
        f"{tls}/listen_certificate": str(cert.resolve()),
        f"{tls}/listen_private_key": str(key.resolve()),
        f"{tls}/connect_certificate": str(cert.resolve()),
        f"{tls}/connect_private_key": str(key.resolve()),
        f"{tls}/enable_mtls": True,
        f"{tls}/verify_name_on_connect": True,
        # A link dies when its certificate expires, rather than living on after rotation.
        f"{tls}/close_link_on_expiration": True,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
    }
    if role == HUB_ROLE:
        entries["access_control"] = access_control(ns, all_agent_ids)
    else:
        # A client that accepted links would be a path around the hub's rules.
        entries["listen/endpoints"] = []
    return entries


def apply_entries(config: zenoh.Config, entries: dict[str, object]) -> zenoh.Config:
    """Insert ``entries`` into ``config`` the way bus.transport does; returns ``config``."""
    for key, value in entries.items():
        config.insert_json5(key, json.dumps(value))
    return config


def link_identities(session: zenoh.Session) -> list[str | None]:
    """Certificate common names of the remote ends of ``session``'s links (None: no mTLS).

    On the hub: which processes are connected; on a client: should be ["router"].
    """
    return [link.auth_identifier for link in session.info.links()]


def _is_loopback(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


def _endpoint_host(endpoint: str) -> str | None:
    # "tcp/127.0.0.1:7447", "tls/[::1]:7447#iface=lo", "unixsock-stream//tmp/sock"
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto.startswith("unixsock"):
        return None
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if address.startswith("["):
        return address[1 : address.find("]")] if "]" in address else address
    return address.rsplit(":", 1)[0] if ":" in address else address


def warn_if_insecure(listen: list[str]) -> str | None:
    """A warning when an insecure (no --secure) process listens beyond loopback, else None."""
    exposed = []
    for endpoint in listen:
        host = _endpoint_host(endpoint)
        if host is not None and not _is_loopback(host):
            exposed.append(endpoint)
    if not exposed:
        return None
    return (
        f"WARNING: listening on {', '.join(exposed)} without --secure: anyone who can reach "
        "this port can read every message and command every vehicle. Use `swarm certs DIR` "
        "and `--secure DIR`, or listen on 127.0.0.1 only."
    )
