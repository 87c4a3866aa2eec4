"""Zenoh key expressions of the swarm (namespace ``ns``, default ``swarm``).

``ns/leader/ref``, ``ns/agent/<id>/state``, ``ns/agent/<id>/health``,
``ns/plant/<id>/meas``, ``ns/plant/<id>/cmd`` and one liveliness token per
process, ``ns/alive/<role>/<id>``. ``ns`` may have several chunks
(``site1/swarm``) but no wildcards or special characters.
"""

from __future__ import annotations

from bus.messages import KIND_CMD, KIND_HEALTH, KIND_MEAS, KIND_REF, KIND_STATE, LEADER_ID, ROLES

DEFAULT_NS = "swarm"

# Characters with a meaning in Zenoh key expressions (wildcards, verbatim, selectors).
_FORBIDDEN = frozenset("*$#?")


def validate_ns(ns: str) -> str:
    """Return ``ns`` if it is a usable namespace, else raise ``ValueError`` naming it."""
    if not isinstance(ns, str) or not ns:
        raise ValueError(f"namespace {ns!r}: must be a non-empty string")
    bad = sorted(_FORBIDDEN.intersection(ns))
    if bad:
        raise ValueError(f"namespace {ns!r}: must not contain {''.join(bad)!r} (Zenoh specials)")
    if any(not chunk for chunk in ns.split("/")):
        raise ValueError(f"namespace {ns!r}: empty chunk (leading, trailing or double '/')")
    if any(c.isspace() for c in ns):
        raise ValueError(f"namespace {ns!r}: must not contain whitespace")
    return ns


def _agent_id(agent_id: int) -> int:
    if type(agent_id) is not int or agent_id < 1:
        raise ValueError(f"agent id {agent_id!r}: must be an int >= 1 (0 is the leader)")
    return agent_id


def leader_ref(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/leader/ref"


def agent_state(ns: str, agent_id: int) -> str:
    return f"{validate_ns(ns)}/agent/{_agent_id(agent_id)}/state"


def agent_health(ns: str, agent_id: int) -> str:
    return f"{validate_ns(ns)}/agent/{_agent_id(agent_id)}/health"


def plant_meas(ns: str, agent_id: int) -> str:
    return f"{validate_ns(ns)}/plant/{_agent_id(agent_id)}/meas"


def plant_cmd(ns: str, agent_id: int) -> str:
    return f"{validate_ns(ns)}/plant/{_agent_id(agent_id)}/cmd"


def liveliness(ns: str, role: str, process_id: int) -> str:
    """Liveliness token key of one process, e.g. ``swarm/alive/agent/3``.

    ``process_id`` is the agent id for agents and any int >= 0 for other roles.
    """
    if role not in ROLES:
        raise ValueError(f"role {role!r}: must be one of {ROLES}")
    if type(process_id) is not int or process_id < 0:
        raise ValueError(f"process id {process_id!r}: must be an int >= 0")
    return f"{validate_ns(ns)}/alive/{role}/{process_id}"


# Patterns for subscribing to every key of one kind.
def all_agent_states(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/agent/*/state"


def all_agent_health(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/agent/*/health"


def all_plant_cmds(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/plant/*/cmd"


def all_plant_meas(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/plant/*/meas"


def all_liveliness(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/alive/**"


def everything(ns: str = DEFAULT_NS) -> str:
    return f"{validate_ns(ns)}/**"


_TAIL_KINDS = {
    ("agent", "state"): KIND_STATE,
    ("agent", "health"): KIND_HEALTH,
    ("plant", "meas"): KIND_MEAS,
    ("plant", "cmd"): KIND_CMD,
}


def _parse_id(text: str) -> int | None:
    # Canonical decimal only: no sign, no leading zeros, so one id has one key.
    if not text.isascii() or not text.isdigit() or (len(text) > 1 and text[0] == "0"):
        return None
    return int(text)


def parse(key: str, ns: str | None = None) -> tuple[str, int] | None:
    """``(kind, id)`` of a message key (kind as in ``bus.messages.KINDS``), else None.

    The leader's reference parses as ``("ref", 0)``. With ``ns`` given, keys of
    other namespaces give None; without it any namespace is accepted.
    """
    if not isinstance(key, str):
        return None
    chunks = key.split("/")
    if len(chunks) >= 3 and chunks[-2:] == ["leader", "ref"]:
        prefix, kind, ident = chunks[:-2], KIND_REF, LEADER_ID
    elif len(chunks) >= 4:
        kind = _TAIL_KINDS.get((chunks[-3], chunks[-1]))
        parsed = _parse_id(chunks[-2])
        if kind is None or parsed is None or parsed < 1:
            return None
        prefix, ident = chunks[:-3], parsed
    else:
        return None
    if not _prefix_ok(prefix, ns):
        return None
    return kind, ident


def parse_liveliness(key: str, ns: str | None = None) -> tuple[str, int] | None:
    """``(role, id)`` of a liveliness key ``ns/alive/<role>/<id>``, else None."""
    if not isinstance(key, str):
        return None
    chunks = key.split("/")
    if len(chunks) < 4 or chunks[-3] != "alive" or chunks[-2] not in ROLES:
        return None
    ident = _parse_id(chunks[-1])
    if ident is None or not _prefix_ok(chunks[:-3], ns):
        return None
    return chunks[-2], ident


def _prefix_ok(prefix: list[str], ns: str | None) -> bool:
    if not prefix:
        return False
    if ns is not None:
        return "/".join(prefix) == ns
    return all(chunk and not _FORBIDDEN.intersection(chunk) for chunk in prefix)
