"""Scenario files: loading, --set overrides, validation, user scenarios that run."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from sitl import scenario
from sitl.scenario import ScenarioError, apply_overrides, from_dict, load, parse_set
from sitl.simulator import InProcessSimulator

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _user_models_importable(monkeypatch):
    # "tests.custom_models:cart" resolves however pytest was started.
    monkeypatch.syspath_prepend(str(REPO))


# A user's scenario: N = 6, order n = 2, a line with a chord, two leader links, own models.
SIX_CARTS = """
name = "six_carts"
[sim]
dt = 0.001
duration = 3.0
rms_window = [2.0, 3.0]
[leader]
kind = "sine"
amplitude = 1.0
omega = 1.0
[graph]
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [2, 5, 0.5]]
leader = [[1, 2.0], [4, 1.0]]
[controller]
alpha = [16.0, 8.0]
beta_n = 0.5
[[agents]]
id = 1
model = "tests.custom_models:cart"
x0 = [0.5, 0.0]
[[agents]]
id = 2
model = "tests.custom_models:cart"
model_args = { phase = 1.0 }
x0 = [-0.5, 0.0]
[[agents]]
id = 3
model = "tests.custom_models:cart"
x0 = [0.2, 0.5]
[[agents]]
id = 4
model = "tests.custom_models:cart"
model_args = { damping = 1.0 }
x0 = [-0.2, 0.0]
[[agents]]
id = 5
model = "tests.custom_models:cart"
x0 = [0.0, 0.3]
[[agents]]
id = 6
model = "tests.custom_models:cart"
model_args = { stiffness = -0.3 }
x0 = [1.0, 0.0]
"""

# Order n = 4, a path graph, only agent 1 hears the leader.
SNAP_CHAIN = """
name = "snap_chain"
[sim]
dt = 0.001
duration = 3.0
rms_window = [2.0, 3.0]
[leader]
amplitude = 1.0
omega = 1.0
[graph]
edges = [[1, 2], [2, 3]]
leader = [[1, 1.0]]
[controller]
alpha = [256.0, 256.0, 96.0, 16.0]   # (s + 4)^4
beta_n = 0.9
[[agents]]
id = 1
model = "tests.custom_models:snap"
x0 = [0.2, 1.0, 0.0, -1.0]
[[agents]]
id = 2
model = "tests.custom_models:snap"
model_args = { gain = 1.0 }
x0 = [-0.2, 1.0, 0.0, -1.0]
[[agents]]
id = 3
model = "tests.custom_models:snap"
x0 = [0.0, 1.0, 0.0, -1.0]
"""


def raw(text: str = SIX_CARTS) -> dict[str, Any]:
    return tomllib.loads(text)


def write(tmp_path: Path, text: str, name: str = "user.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- the paper's scenarios ---------------------------------------------------------------------


def test_builtin_scenarios_are_listed():
    assert {"paper_case1.toml", "paper_case2.toml"} <= set(scenario.builtin_scenarios())


@pytest.mark.parametrize("name", ["paper_case1", "paper_case2", "paper_case1.toml"])
def test_paper_scenarios_load_with_the_papers_settings(name):
    sc = load(name)
    assert sc.agent_ids == [1, 2, 3, 4] and (sc.n, sc.m) == (3, 1)
    assert (sc.dt, sc.duration, sc.steps, sc.rms_window) == (0.001, 15.0, 15000, (10.0, 15.0))
    # Note 5: the inferred ring 1-2-3-4-1, B = diag(1, 1, 0, 0).
    assert sc.edges == {(1, 2): 1.0, (2, 3): 1.0, (3, 4): 1.0, (1, 4): 1.0}
    assert sc.b == {1: 1.0, 2: 1.0}
    assert sc.neighbours(1) == {2: 1.0, 4: 1.0} and sc.neighbours(3) == {2: 1.0, 4: 1.0}
    p = sc.controller_params(3)
    assert p.alpha == (40.0, 30.0, 15.0) and p.beta == pytest.approx((1 / 4, 1 / 3, 1 / 2))
    assert (p.K, p.K0, p.omega, p.p, p.a) == (
        (100.0, 100.0),
        (10.0, 10.0),
        (0.01, 0.01),
        (5.0, 5.0),
        100.0,
    )
    assert [a.x0 for a in sc.agents] == [
        [1.0, 0.2, 0.0],
        [0.5, 0.2, 0.0],
        [-0.5, 0.2, 0.0],
        [-1.0, 0.2, 0.0],
    ]
    assert [a.sd0 for a in sc.agents] == [[0.1], [0.2], [0.2], [0.1]]
    ref = sc.leader()
    assert (ref.amplitude, ref.omega) == ([2.0], [2.0])  # y0 = 2 sin(2 t)
    agent = sc.make_agent(2)
    assert agent.b == 1.0 and agent.neighbour_ids == (1, 3)


def test_case2_is_output_feedback_with_the_cascaded_observer():
    sc = load("paper_case2")
    assert sc.measurement == "output"
    obs = sc.observer_params()
    assert (obs.gamma, obs.M, obs.eps) == ((2.0, 1.0, 1.0), (10.0, 5.0), 0.005)
    assert load("paper_case1").observer_params() is None


def test_unknown_scenario_names_the_builtins():
    with pytest.raises(ScenarioError, match="not found.*paper_case1"):
        load("no_such_scenario")


def test_a_file_that_is_not_toml_is_reported(tmp_path):
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(write(tmp_path, "name = \n"))


# --- --set overrides -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("expr", "path", "value"),
    [
        ("observer.eps=0.001", ["observer", "eps"], 0.001),
        ("sim.duration=2", ["sim", "duration"], 2),
        ("controller.alpha=[1.0, 2.0, 3.0]", ["controller", "alpha"], [1.0, 2.0, 3.0]),
        ('controller.law="linear"', ["controller", "law"], "linear"),
        ("controller.law=linear", ["controller", "law"], "linear"),  # a bare word
        ("sim.flag=true", ["sim", "flag"], True),
        ("agents.3.x0=[0.0, 0.1, 0.2]", ["agents", 3, "x0"], [0.0, 0.1, 0.2]),
        (" sim.dt = 0.002 ", ["sim", "dt"], 0.002),
        ('leader.kind="constant"', ["leader", "kind"], "constant"),
    ],
)
def test_parse_set_takes_dotted_keys_and_toml_values(expr, path, value):
    assert parse_set(expr) == (path, value)


@pytest.mark.parametrize(
    ("expr", "message"),
    [
        ("observer.eps", "expected dotted.key=value"),
        ("=1", "empty key"),
        ("sim..dt=1", "empty key"),
        ("sim.dt.=1", "empty key"),
        ("controller.alpha=[1.0, 2.0", "is not a TOML value"),
        ("controller.law=two words", "strings need quotes"),
    ],
)
def test_parse_set_errors(expr, message):
    with pytest.raises(ScenarioError, match="--set") as info:
        parse_set(expr)
    assert message in str(info.value)


def test_agents_are_addressed_by_id_not_position():
    data = raw()
    data["agents"].reverse()  # id 6 is first in the list now
    out = apply_overrides(data, ["agents.2.x0=[9.0, 9.0]", "agents.6.sd0=0.5"])
    by_id = {a["id"]: a for a in out["agents"]}
    assert by_id[2]["x0"] == [9.0, 9.0] and by_id[6]["sd0"] == 0.5
    assert by_id[1]["x0"] == [0.5, 0.0]
    assert data["agents"][4]["x0"] == [-0.5, 0.0]  # the input is not modified


def test_overrides_create_missing_tables_and_nest():
    out = apply_overrides(raw(), ["observer.eps=0.001", "agents.1.controller.p=7.0"])
    assert out["observer"] == {"eps": 0.001}
    assert out["agents"][0]["controller"] == {"p": 7.0}


@pytest.mark.parametrize(
    ("expr", "message"),
    [
        ("agents.9.x0=[0.0, 0.0]", "no agent with id 9"),
        ("agents.first.x0=[0.0, 0.0]", "must be an agent id"),
        ("sim.dt.value=1", "sim.dt is a value, not a table"),
        ("agents.9=1", "no agent with id 9"),
    ],
)
def test_override_addressing_errors(expr, message):
    with pytest.raises(ScenarioError, match=message):
        apply_overrides(raw(), [expr])


def test_load_applies_overrides_and_validates_the_result():
    sc = load(
        "paper_case2",
        ["observer.eps=0.001", "agents.3.x0=[0.0, 0.0, 0.0]", "controller.law=linear"],
    )
    assert sc.observer_params().eps == 0.001
    assert sc.agent_spec(3).x0 == [0.0, 0.0, 0.0]
    assert sc.controller_params(1).law == "linear"
    with pytest.raises(ScenarioError, match="controller.alpha"):
        load("paper_case1", ["controller.alpha=[1.0, 1.0, 10.0, 3.0]"])


# --- graph validation ------------------------------------------------------------------------


def with_graph(**graph: Any) -> dict[str, Any]:
    data = raw()
    data["graph"] = {**data["graph"], **graph}
    return data


@pytest.mark.parametrize(
    ("graph", "message"),
    [
        ({"edges": [[1, 2], [2, 3], [4, 5], [5, 6]]}, "not connected; agents 1, 2, 3"),
        ({"edges": [[1, 2], [2, 3], [3, 4], [4, 5]]}, "agents 6 are cut off"),
        ({"leader": []}, "no follower is linked to the leader"),
        ({"edges": [[1, 2], [2, 7]]}, "agent ids must be among"),
        ({"edges": [[0, 1], [1, 2]]}, "agent ids must be among"),
        ({"edges": [[1, 1], [1, 2]]}, "no self-loops"),
        ({"edges": [[1, 2], [2, 1]]}, "listed twice"),
        ({"edges": [[1, 2], [1, 2, 0.5]]}, "listed twice"),
        ({"edges": [[1, 2, 3, 4]]}, "must be [i, j] or [i, j, weight]"),
        ({"edges": [[1, 2, 0.0]]}, "weight must be > 0"),
        ({"edges": [[1, 2, -1.0]]}, "weight must be > 0"),
        ({"leader": [[7, 1.0]]}, "agent 7 is not among"),
        ({"leader": [[1, 0.0]]}, "b_i must be > 0"),
        ({"leader": [[1]]}, "must be [agent, b_i]"),
    ],
)
def test_graph_errors_are_named(graph, message):
    with pytest.raises(ScenarioError) as info:
        from_dict(with_graph(**graph))
    assert message in str(info.value)


def test_weights_and_neighbours_come_from_the_graph():
    sc = from_dict(raw())
    assert sc.edges[(2, 5)] == 0.5
    assert sc.neighbours(5) == {2: 0.5, 4: 1.0, 6: 1.0}
    assert sc.b == {1: 2.0, 4: 1.0}


# --- unknown keys, everywhere ----------------------------------------------------------------


def mutate(path: list[Any], value: Any, text: str = SIX_CARTS) -> dict[str, Any]:
    data = raw(text)
    node = data
    for part in path[:-1]:
        node = node.setdefault(part, {}) if isinstance(part, str) else node[part]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize(
    ("path", "message"),
    [
        (["simulation"], "unknown top-level key(s) ['simulation']"),
        (["sim", "steps"], "sim: unknown key(s) ['steps']"),
        (["agents", 1, "mass"], "agent 2: unknown key(s) ['mass']"),
        (["controller", "gain"], "agent 1: controller: unknown key(s) ['gain']"),
        (["agents", 2, "controller", "P"], "agent 3: controller: unknown key(s) ['P']"),
        (["leader", "frequency"], "leader: unknown key(s) ['frequency']"),
    ],
)
def test_unknown_keys_are_rejected_with_the_key_named(path, message):
    with pytest.raises(ScenarioError) as info:
        from_dict(mutate(path, 1.0))
    assert message in str(info.value)


def test_unknown_observer_key_is_rejected_in_output_mode():
    data = mutate(["sim", "measurement"], "output")
    data["observer"] = {"gamma": [2.0, 1.0], "M": [10.0], "eps": 0.005, "eps2": 0.1}
    with pytest.raises(ScenarioError, match=r"observer: unknown key\(s\) \['eps2'\]"):
        from_dict(data)


def test_unknown_staleness_key_is_rejected_before_the_first_step():
    data = mutate(["staleness", "neighbour_timout"], 0.1)
    with pytest.raises(ValueError, match="neighbour_timout"):
        InProcessSimulator(from_dict(data))


def test_unknown_bus_key_is_rejected():
    with pytest.raises(ScenarioError, match="lsiten"):
        from_dict(mutate(["bus", "lsiten"], ["tcp/127.0.0.1:7447"]))


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (["sim", "dt"], 0.0, "sim.dt must be > 0"),
        (["sim", "dt"], "1ms", "sim.dt must be a finite number"),
        (["sim", "duration"], -1.0, "sim.duration must be > 0"),
        (["sim", "rms_window"], [2.0], "sim.rms_window must be [t0, t1]"),
        (["sim", "rms_window"], [2.0, 1.0], "0 <= t0 < t1 <= duration"),
        (["sim", "rms_window"], [1.0, 30.0], "0 <= t0 < t1 <= duration"),
        (["sim", "measurement"], "partial", 'sim.measurement must be "full" or "output"'),
        (["agents", 0, "id"], 0, "agents[0].id must be an int >= 1 (0 is the leader)"),
        (["agents", 0, "id"], True, "agents[0].id must be an int >= 1"),
        (["agents", 1, "id"], 1, "agents[1].id 1 is used twice"),
        (["agents", 0, "x0"], [0.0], "agent 1: x0 must list 2 numbers"),
        (["agents", 0, "x0"], [0.0, "a"], "agent 1: x0 must be a finite number"),
        (["agents", 0, "sd0"], [0.1, 0.2], "agent 1: sd0 needs 1 values"),
        (["agents", 0, "model"], 5, "agent 1: model = 'package.module:factory' is required"),
        (["agents", 0, "model"], "tests.custom_models:nope", "has no attribute 'nope'"),
        (["agents", 0, "model_args"], {"mass": 1.0}, "agent 1: model 'tests.custom_models:cart'"),
        (["agents", 0, "controller"], 5, "controller overrides must be a table"),
        (["agents", 0, "model"], "sitl.models:paper_agent", "share one order n"),
        (["controller", "alpha"], [1.0, -1.0], "controller.alpha[1] must be > 0"),
        (["leader", "kind"], "square", "leader: leader.kind must be one of"),
    ],
)
def test_invalid_values_are_named(path, value, message):
    data = mutate(path, value)
    if path[:3] == ["agents", 0, "model"] and value == "sitl.models:paper_agent":
        data["agents"][0]["model_args"] = {"index": 1}
        data["agents"][0]["x0"] = [0.0, 0.0, 0.0]
    with pytest.raises(ScenarioError) as info:
        from_dict(data)
    assert message in str(info.value)


def test_no_agents_is_an_error():
    data = raw()
    data["agents"] = []
    with pytest.raises(ScenarioError, match="at least one agent"):
        from_dict(data)


def test_per_agent_controller_overrides_merge_over_the_shared_table():
    data = raw()
    data["agents"][3]["controller"] = {"p": 7.0, "law": "linear"}
    sc = from_dict(data)
    assert sc.controller_params(4).p == (7.0, 7.0) and sc.controller_params(4).law == "linear"
    assert sc.controller_params(1).p == (5.0, 5.0) and sc.controller_params(1).law == "barrier"
    with pytest.raises(ScenarioError, match="no agent with id 9"):
        sc.agent_spec(9)


# --- user scenarios run without a code change -------------------------------------------------


def run(path: Path, overrides: list[str] | None = None) -> dict[str, Any]:
    result = InProcessSimulator(load(path, overrides or [])).run()
    return result.metrics


def test_six_agents_of_order_two_with_a_user_model_converge(tmp_path):
    m = run(write(tmp_path, SIX_CARTS))
    assert m["agents"] == [1, 2, 3, 4, 5, 6] and m["diverged"] is False
    assert m["steps"] == 3000 and m["window_samples"] == 1000
    assert max(m["rms_tracking"]) < 1e-3
    assert max(m["rms_consensus"]) < 1e-2


def test_order_two_output_feedback_is_full_state_feedback(tmp_path):
    # n = 2 has no intermediate state: y and x_n are both measured (note 8), so the
    # observer must change nothing.
    path = write(tmp_path, SIX_CARTS)
    obs = [
        "sim.measurement=output",
        "observer.gamma=[2.0, 1.0]",
        "observer.M=[10.0]",
        "observer.eps=0.005",
        "sim.duration=1.0",
        "sim.rms_window=[0.5, 1.0]",
    ]
    full = run(path, ["sim.duration=1.0", "sim.rms_window=[0.5, 1.0]"])
    out = run(path, obs)
    assert out["rms_tracking"] == full["rms_tracking"]


def test_order_four_chain_with_one_leader_link_converges(tmp_path):
    m = run(write(tmp_path, SNAP_CHAIN))
    assert m["agents"] == [1, 2, 3] and m["diverged"] is False
    assert max(m["rms_tracking"]) < 1e-2


def test_user_models_can_also_live_next_to_the_scenario(tmp_path, monkeypatch):
    (tmp_path / "my_plant.py").write_text(
        "class P:\n"
        "    n = 2\n"
        "    def f(self, x): return -x[1]\n"
        "    def g(self, x): return 2.0\n"
        "    def d(self, x, t): return 0.05\n"
        "def make(): return P()\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    text = SIX_CARTS.replace("tests.custom_models:cart", "my_plant:make")
    text = "\n".join(line for line in text.splitlines() if not line.startswith("model_args"))
    data = tomllib.loads(text)
    data["sim"].update(duration=1.0, rms_window=[0.5, 1.0])
    sc = from_dict(copy.deepcopy(data))
    assert type(sc.models[1]).__module__ == "my_plant"
    assert InProcessSimulator(sc).run().metrics["diverged"] is False
