"""Scenario files (TOML): loading, ``--set`` overrides, validation, and building the parts.

Every error names the key and the rule, e.g. ``graph: agents 3, 4 are not
connected to the others (Assumption 3)``.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from bus.agent_node import AgentNode, StalenessPolicy
from bus.faults import FaultPlan
from firmware_py.agent import AgentController
from firmware_py.model import Model, build_model
from firmware_py.params import ControllerParams, ObserverParams, ParameterError

from .leader import LeaderReference

_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*")
TOP_KEYS = {
    "name",
    "description",
    "sim",
    "leader",
    "graph",
    "controller",
    "observer",
    "agents",
    "faults",
    "bus",
    "staleness",
    "vehicles",
    "formation",
}
SIM_KEYS = {"dt", "duration", "rms_window", "measurement"}
# The scenario's [bus] table: defaults under the CLI flags of every process and of swarm run.
BUS_KEYS = ("listen", "connect", "ns", "mode", "state_every")


class ScenarioError(ValueError):
    """A scenario file or override is invalid; the message names the key."""


@dataclass
class AgentSpec:
    id: int
    model: str
    model_args: dict[str, Any]
    x0: list[float]
    sd0: list[float]
    controller: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Scenario:
    name: str
    path: str
    raw: dict[str, Any]
    dt: float
    duration: float
    rms_window: tuple[float, float]
    measurement: str
    leader_table: dict[str, Any]
    edges: dict[tuple[int, int], float]
    b: dict[int, float]
    controller: dict[str, Any]
    observer: dict[str, Any]
    agents: list[AgentSpec]
    faults: list[dict[str, Any]]
    bus: dict[str, Any]
    staleness: dict[str, Any]
    n: int = 0
    m: int = 1
    models: dict[int, Model] = field(default_factory=dict)

    @property
    def agent_ids(self) -> list[int]:
        return [a.id for a in self.agents]

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def neighbours(self, agent_id: int) -> dict[int, float]:
        out: dict[int, float] = {}
        for (i, j), w in self.edges.items():
            if i == agent_id:
                out[j] = w
            elif j == agent_id:
                out[i] = w
        return dict(sorted(out.items()))

    def agent_spec(self, agent_id: int) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ScenarioError(f"no agent with id {agent_id}; agents are {self.agent_ids}")

    def controller_params(self, agent_id: int) -> ControllerParams:
        table = dict(self.controller)
        table.update(self.agent_spec(agent_id).controller)
        try:
            return ControllerParams.from_mapping(self.n, table)
        except ParameterError as exc:
            raise ScenarioError(f"agent {agent_id}: {exc}") from exc

    def observer_params(self) -> ObserverParams | None:
        if self.measurement != "output":
            return None
        try:
            return ObserverParams.from_mapping(self.n, self.observer)
        except ParameterError as exc:
            raise ScenarioError(str(exc)) from exc

    @property
    def state_every(self) -> int:
        """``bus.state_every``: agents publish their state every this many steps (default 1).

        On the wire in every mode, and modelled by the in-process simulator, so ``swarm sim``
        predicts what ``swarm run`` flies."""
        return self.bus.get("state_every", 1)

    def make_node(self, agent_id: int, faults: FaultPlan | None = None) -> AgentNode:
        """Agent ``agent_id``'s bus-facing node: a fresh controller, the scenario's staleness
        policy and formation offset, and ``faults`` (default: the scenario's own tables)."""
        plan = faults if faults is not None else FaultPlan.from_config(self.faults, 0)
        offset = self.agent_spec(agent_id).extra.get("offset")
        return AgentNode(self.make_agent(agent_id), plan, StalenessPolicy(self.staleness), offset)

    def leader(self) -> LeaderReference:
        try:
            return LeaderReference.from_mapping(self.n, self.m, self.leader_table)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"leader: {exc}") from exc

    def make_agent(self, agent_id: int) -> AgentController:
        spec = self.agent_spec(agent_id)
        return AgentController(
            agent_id,
            self.models[agent_id],
            self.controller_params(agent_id),
            self.neighbours(agent_id),
            self.b.get(agent_id, 0.0),
            self.dt,
            measurement=self.measurement,
            observer=self.observer_params(),
            s_d0=spec.sd0,
        )


def builtin_scenarios() -> list[str]:
    return sorted(
        p.name for p in resources.files("sitl.scenarios").iterdir() if p.name.endswith(".toml")
    )


def resolve_path(path: str | Path) -> Path:
    """A file path, or the name of a built-in scenario (``paper_case1``)."""
    p = Path(path)
    if p.exists():
        return p
    name = p.name if p.name.endswith(".toml") else p.name + ".toml"
    candidate = resources.files("sitl.scenarios") / name
    if candidate.is_file():
        return Path(str(candidate))
    raise ScenarioError(
        f"scenario {str(path)!r} not found (built-in: {', '.join(builtin_scenarios())})"
    )


def parse_set(expr: str) -> tuple[list[str | int], Any]:
    """``dotted.key=value``, a TOML value (``observer.eps=0.001``, ``controller.law=linear``)."""
    if "=" not in expr:
        raise ScenarioError(f"--set {expr!r}: expected dotted.key=value")
    key, _, value = expr.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ScenarioError(f"--set {expr!r}: empty key")
    value = value.strip()
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError as exc:
        if _BARE_WORD.fullmatch(value):
            # --set controller.law=linear: a bare word is the string it spells.
            return [int(p) if p.isdigit() else p for p in key.split(".")], value
        raise ScenarioError(
            f"--set {expr!r}: {value!r} is not a TOML value ({exc}); strings need quotes, "
            f"e.g. --set '{key}=\"{value}\"'"
        ) from exc
    path: list[str | int] = [int(p) if p.isdigit() else p for p in key.split(".")]
    return path, parsed


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    data = copy.deepcopy(raw)
    for expr in overrides:
        path, value = parse_set(expr)
        node: Any = data
        for i, part in enumerate(path[:-1]):
            if isinstance(node, list):
                idx = _agent_index(node, part, expr)
                node = node[idx]
            elif isinstance(node, dict):
                nxt = node.get(part)
                if nxt is None:
                    nxt = {}
                    node[part] = nxt
                elif not isinstance(nxt, dict | list):
                    dotted = ".".join(map(str, path[: i + 1]))
                    raise ScenarioError(f"--set {expr!r}: {dotted} is a value, not a table")
                node = nxt
        last = path[-1]
        if isinstance(node, list):
            node[_agent_index(node, last, expr)] = value
        else:
            node[last] = value
    return data


def _agent_index(node: list[Any], part: str | int, expr: str) -> int:
    """``agents.3.x0`` addresses the agent whose id is 3 (not list position 3)."""
    if not isinstance(part, int):
        raise ScenarioError(f"--set {expr!r}: {part!r} must be an agent id")
    for idx, item in enumerate(node):
        if isinstance(item, dict) and item.get("id") == part:
            return idx
    raise ScenarioError(f"--set {expr!r}: no agent with id {part}")


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    p = resolve_path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc
    return from_dict(apply_overrides(raw, overrides), str(p))


def _num(where: str, v: Any, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ScenarioError(f"{where} must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ScenarioError(f"{where} must be > 0, got {v!r}")
    return float(v)


def from_dict(raw: dict[str, Any], path: str = "<dict>") -> Scenario:
    unknown = sorted(set(raw) - TOP_KEYS)
    if unknown:
        raise ScenarioError(f"unknown top-level key(s) {unknown}; known: {sorted(TOP_KEYS)}")
    sim = raw.get("sim", {})
    bad = sorted(set(sim) - SIM_KEYS)
    if bad:
        raise ScenarioError(f"sim: unknown key(s) {bad}; known: {sorted(SIM_KEYS)}")
    dt = _num("sim.dt", sim.get("dt", 0.001), positive=True)
    duration = _num("sim.duration", sim.get("duration", 15.0), positive=True)
    window = sim.get("rms_window", [max(0.0, duration - 5.0), duration])
    if not (isinstance(window, list) and len(window) == 2):
        raise ScenarioError(f"sim.rms_window must be [t0, t1], got {window!r}")
    w0, w1 = _num("sim.rms_window[0]", window[0]), _num("sim.rms_window[1]", window[1])
    if not 0 <= w0 < w1 <= duration + 1e-9:
        raise ScenarioError(
            f"sim.rms_window [{w0}, {w1}] must satisfy 0 <= t0 < t1 <= duration ({duration}); "
            "set sim.rms_window together with sim.duration"
        )
    measurement = sim.get("measurement", "full")
    if measurement not in ("full", "output"):
        raise ScenarioError(f'sim.measurement must be "full" or "output", got {measurement!r}')

    agents_raw = raw.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise ScenarioError("[[agents]] is required: at least one agent")
    agents: list[AgentSpec] = []
    models: dict[int, Model] = {}
    for k, a in enumerate(agents_raw):
        where = f"agents[{k}]"
        if not isinstance(a, dict):
            raise ScenarioError(f"{where} must be a table")
        aid = a.get("id")
        if isinstance(aid, bool) or not isinstance(aid, int) or aid < 1:
            raise ScenarioError(f"{where}.id must be an int >= 1 (0 is the leader), got {aid!r}")
        if aid in models:
            raise ScenarioError(f"{where}.id {aid} is used twice")
        known = {"id", "model", "model_args", "x0", "sd0", "controller", "offset", "vehicle"}
        bad = sorted(set(a) - known)
        if bad:
            raise ScenarioError(f"agent {aid}: unknown key(s) {bad}; known: {sorted(known)}")
        model_path = a.get("model")
        if not isinstance(model_path, str):
            raise ScenarioError(f"agent {aid}: model = 'package.module:factory' is required")
        args = a.get("model_args", {})
        try:
            model = build_model(model_path, args)
        except ValueError as exc:
            raise ScenarioError(f"agent {aid}: {exc}") from exc
        models[aid] = model
        mm = int(getattr(model, "m", 1))
        x0 = a.get("x0", [0.0] * (model.n * mm))
        if not isinstance(x0, list) or len(x0) != model.n * mm:
            raise ScenarioError(f"agent {aid}: x0 must list {model.n * mm} numbers, got {x0!r}")
        x0 = [_num(f"agent {aid}: x0", v) for v in x0]
        sd0 = a.get("sd0", 0.0)
        sd0 = [_num(f"agent {aid}: sd0", v) for v in (sd0 if isinstance(sd0, list) else [sd0] * mm)]
        if len(sd0) != mm:
            raise ScenarioError(f"agent {aid}: sd0 needs {mm} values, got {len(sd0)}")
        ctrl = a.get("controller", {})
        if not isinstance(ctrl, dict):
            raise ScenarioError(f"agent {aid}: controller overrides must be a table")
        extra = {k: a[k] for k in ("offset", "vehicle") if k in a}
        agents.append(AgentSpec(aid, model_path, dict(args), x0, sd0, dict(ctrl), extra))
    orders = {(mod.n, int(getattr(mod, "m", 1))) for mod in models.values()}
    if len(orders) != 1:
        raise ScenarioError(
            f"all agents must share one order n and axis count m, got {sorted(orders)}"
        )
    n, m = orders.pop()

    ids = set(models)
    graph = raw.get("graph", {})
    edges: dict[tuple[int, int], float] = {}
    for k, e in enumerate(graph.get("edges", [])):
        if not isinstance(e, list) or len(e) not in (2, 3):
            raise ScenarioError(f"graph.edges[{k}] must be [i, j] or [i, j, weight], got {e!r}")
        i, j = e[0], e[1]
        w = _num(f"graph.edges[{k}] weight", e[2], positive=True) if len(e) == 3 else 1.0
        if i not in ids or j not in ids:
            raise ScenarioError(f"graph.edges[{k}] = {e!r}: agent ids must be among {sorted(ids)}")
        if i == j:
            raise ScenarioError(f"graph.edges[{k}] = {e!r}: no self-loops")
        key = (min(i, j), max(i, j))
        if key in edges:
            raise ScenarioError(f"graph.edges[{k}] = {e!r}: edge {key} listed twice")
        edges[key] = w
    b: dict[int, float] = {}
    for k, e in enumerate(graph.get("leader", [])):
        if not isinstance(e, list) or len(e) != 2:
            raise ScenarioError(f"graph.leader[{k}] must be [agent, b_i], got {e!r}")
        if e[0] not in ids:
            raise ScenarioError(f"graph.leader[{k}]: agent {e[0]!r} is not among {sorted(ids)}")
        b[e[0]] = _num(f"graph.leader[{k}] b_i", e[1], positive=True)
    check_graph(sorted(ids), edges, b)

    bus_table = raw.get("bus", {})
    if not isinstance(bus_table, dict):
        raise ScenarioError("[bus] must be a table")
    bad = sorted(set(bus_table) - set(BUS_KEYS))
    if bad:
        raise ScenarioError(f"bus: unknown key(s) {bad}; known: {sorted(BUS_KEYS)}")
    every = bus_table.get("state_every", 1)
    if isinstance(every, bool) or not isinstance(every, int) or not 1 <= every <= 1000:
        raise ScenarioError(f"bus.state_every must be an int in 1..1000, got {every!r}")
    try:
        StalenessPolicy(raw.get("staleness", {}))
        FaultPlan.from_config(raw.get("faults", []), 0)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc

    sc = Scenario(
        name=str(raw.get("name", Path(path).stem)),
        path=path,
        raw=raw,
        dt=dt,
        duration=duration,
        rms_window=(w0, w1),
        measurement=measurement,
        leader_table=dict(raw.get("leader", {})),
        edges=edges,
        b=b,
        controller=dict(raw.get("controller", {})),
        observer=dict(raw.get("observer", {})),
        agents=agents,
        faults=list(raw.get("faults", [])),
        bus=dict(raw.get("bus", {})),
        staleness=dict(raw.get("staleness", {})),
        n=n,
        m=m,
        models=models,
    )
    # Fail at load time, not in the first step: build every parameter set once.
    for aid in sc.agent_ids:
        sc.controller_params(aid)
    sc.observer_params()
    sc.leader()
    return sc


def check_graph(
    ids: Sequence[int], edges: Mapping[tuple[int, int], float], b: Mapping[int, float]
) -> None:
    """Assumption 3: the follower graph is connected and at least one follower hears the leader."""
    if not b:
        raise ScenarioError("graph.leader: no follower is linked to the leader (Assumption 3)")
    parent = {i: i for i in ids}

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in edges:
        parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in ids:
        groups.setdefault(find(i), []).append(i)
    if len(groups) > 1:
        parts = sorted(groups.values(), key=len)
        rest = ", ".join(str(i) for i in parts[0])
        raise ScenarioError(
            f"graph: the follower graph is not connected; agents {rest} are cut off from the "
            f"others (Assumption 3)"
        )
