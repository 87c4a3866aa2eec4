"""Key expressions (bus.keys)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus import keys


def test_default_keys():
    assert keys.leader_ref() == "swarm/leader/ref"
    assert keys.agent_state("swarm", 3) == "swarm/agent/3/state"
    assert keys.agent_health("swarm", 3) == "swarm/agent/3/health"
    assert keys.plant_meas("swarm", 3) == "swarm/plant/3/meas"
    assert keys.plant_cmd("swarm", 3) == "swarm/plant/3/cmd"
    assert keys.liveliness("swarm", "agent", 3) == "swarm/alive/agent/3"
    assert keys.liveliness("lab/a", "plant", 0) == "lab/a/alive/plant/0"
    assert keys.all_agent_states("x") == "x/agent/*/state"
    assert keys.all_liveliness() == "swarm/alive/**"


@pytest.mark.parametrize("ns", ["", "a*", "**", "a/$*", "a#b", "a?b", "/a", "a/", "a//b", "a b", 3])
def test_bad_namespaces_raise_naming_the_namespace(ns):
    with pytest.raises(ValueError, match="namespace"):
        keys.agent_state(ns, 1)


@pytest.mark.parametrize("bad_id", [0, -1, True, 1.0, "1"])
def test_bad_agent_ids_raise(bad_id):
    with pytest.raises(ValueError, match="agent id"):
        keys.agent_state("swarm", bad_id)


def test_liveliness_checks_role_and_id():
    with pytest.raises(ValueError, match="role"):
        keys.liveliness("swarm", "pilot", 1)
    with pytest.raises(ValueError, match="process id"):
        keys.liveliness("swarm", "agent", -1)


def test_parse_round_trips_every_message_key():
    for ns in ("swarm", "site1/swarm"):
        assert keys.parse(keys.leader_ref(ns)) == ("ref", 0)
        assert keys.parse(keys.agent_state(ns, 12)) == ("state", 12)
        assert keys.parse(keys.agent_health(ns, 12)) == ("health", 12)
        assert keys.parse(keys.plant_meas(ns, 12)) == ("meas", 12)
        assert keys.parse(keys.plant_cmd(ns, 12)) == ("cmd", 12)
        assert keys.parse(keys.agent_state(ns, 12), ns=ns) == ("state", 12)
        assert keys.parse_liveliness(keys.liveliness(ns, "leader", 0), ns=ns) == ("leader", 0)


@pytest.mark.parametrize(
    "key",
    [
        "swarm/agent/0/state",
        "swarm/agent/-1/state",
        "swarm/agent/01/state",
        "swarm/agent/x/state",
        "swarm/agent/1/cmd",
        "swarm/plant/1/state",
        "swarm/agent/*/state",
        "agent/1/state",
        "leader/ref",
        "*/leader/ref",
        "swarm/alive/agent/1",
        "",
        None,
    ],
)
def test_parse_rejects_non_message_keys(key):
    assert keys.parse(key) is None


def test_parse_with_namespace_filters_other_namespaces():
    assert keys.parse("other/agent/1/state", ns="swarm") is None
    assert keys.parse_liveliness("other/alive/agent/1", ns="swarm") is None
    assert keys.parse_liveliness("swarm/alive/pilot/1") is None
    assert keys.parse_liveliness("swarm/alive/agent/1x") is None


@given(st.integers(min_value=1, max_value=10**12))
def test_parse_inverts_agent_state(agent_id):
    assert keys.parse(keys.agent_state("swarm", agent_id)) == ("state", agent_id)
