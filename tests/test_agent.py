"""One agent's firmware step, sense/act/hold (firmware_py.agent)."""

from __future__ import annotations

import math
import tracemalloc

import pytest

from firmware_py.agent import AgentController
from firmware_py.params import ControllerParams, ObserverParams
from firmware_py.signals import LeaderSlot, NeighbourSlot
from sitl.leader import LeaderReference
from sitl.models import double_integrator, paper_agent
from sitl.plant import Plant

DT = 1e-3
TABLE1 = {"alpha": [40.0, 30.0, 15.0], "beta_n": 0.5}
OBSERVER = ObserverParams.from_mapping(
    3, {"gamma": [2.0, 1.0, 1.0], "M": [10.0, 5.0], "eps": 0.005}
)


def params(n: int = 3, **changes) -> ControllerParams:
    table = dict(TABLE1) if n == 3 else {"alpha": [4.0, 4.0], "beta_n": 0.5}
    # These pin the paper's sampling (forward Euler, tanh): issue 17 made another the default.
    table["discretisation"] = "paper"
    table.update(changes)
    return ControllerParams.from_mapping(n, table)


def paper_controller(measurement: str = "full", **kw) -> AgentController:
    return AgentController(
        1,
        paper_agent(1),
        params(),
        {2: 1.0, 4: 1.0},
        1.0,
        DT,
        measurement=measurement,
        observer=OBSERVER if measurement == "output" else None,
        s_d0=0.1,
        **kw,
    )


class Inputs:
    """Neighbours 2 and 4 and the leader y0 = 2 sin(2t), all following the leader."""

    def __init__(self) -> None:
        self.slots = [NeighbourSlot(2, 1.0, 3), NeighbourSlot(4, 1.0, 3)]
        self.leader = LeaderSlot(3)
        self.ref = LeaderReference(3, amplitude=2.0, omega=2.0)

    def at(self, t: float) -> None:
        y = self.ref.derivatives(t, self.leader.y)
        self.leader.stamp, self.leader.valid = t, True
        for s in self.slots:
            s.x[0], s.x[1], s.x[2] = y[0], y[1], y[2]
            s.nu[0] = y[3]
            s.stamp, s.valid = t, True


def step(c: AgentController, inputs: Inputs, x, t: float) -> list[float]:
    inputs.at(t)
    for k in range(len(x)):
        c.meas[k] = x[k]
    c.sense(t)
    return c.act(t, inputs.slots, inputs.leader)


# --- sense / act -----------------------------------------------------------------------------


def test_sense_publishes_state_and_nu_and_act_publishes_u():
    c = paper_controller()
    model = paper_agent(1)
    inputs = Inputs()
    x = [1.0, 0.2, 0.0]
    c.meas[:] = x
    c.sense(0.0)
    assert c.state == x  # full state: the estimate is the measurement
    d_hat0 = c.d_hat[0]
    assert d_hat0 == pytest.approx(-(10.0 + 100.0 * 0.1 * DT) * math.tanh(100.0 * 0.1))
    # nu = f + g u(prev) + d_hat (note 7), with u(prev) = 0 at start.
    assert c.nu[0] == pytest.approx(model.f(x) + d_hat0)
    inputs.at(0.0)
    u = c.act(0.0, inputs.slots, inputs.leader)
    assert u is c.u and math.isfinite(u[0]) and c.steps == 1
    x2 = [1.0005, 0.2, 0.01]
    c.meas[:] = x2
    c.sense(DT)
    assert c.nu[0] == pytest.approx(model.f(x2) + model.g(x2) * u[0] + c.d_hat[0])


def test_closed_loop_with_the_plant_tracks_the_leader():
    c = paper_controller()
    plant = Plant([paper_agent(1)], [[1.0, 0.2, 0.0]])
    inputs = Inputs()
    for k in range(6000):
        t = k * DT
        u = step(c, inputs, plant.x[0], t)
        plant.step(t, [u], DT)
    assert c.numeric_faults == 0
    assert abs(plant.x[0][0] - 2.0 * math.sin(2.0 * 6.0)) < 0.05


def test_output_mode_uses_only_y_and_x_n():
    a, b = paper_controller("output"), paper_controller("output")
    ia, ib = Inputs(), Inputs()
    for k in range(300):
        t = k * DT
        y, xn = 2.0 * math.sin(2 * t) + 0.3, -8.0 * math.sin(2 * t)
        ua = list(step(a, ia, [y, 4.0 * math.cos(2 * t), xn], t))
        ub = list(step(b, ib, [y, 1e6 * (-1) ** k, xn], t))  # garbage in the middle
        assert ua == ub and a.state == b.state and a.nu == b.nu
        assert a.state[0] == y and a.state[2] == xn  # measured entries pass through
        assert abs(a.state[1]) <= OBSERVER.M[0]  # the estimate, never the garbage
    assert a.numeric_faults == b.numeric_faults == 0


def test_output_mode_estimate_converges_to_the_true_x2():
    c = paper_controller("output")
    inputs = Inputs()
    for k in range(2001):
        t = k * DT
        step(c, inputs, [2.0 * math.sin(2 * t), 123.0, -8.0 * math.sin(2 * t)], t)
    assert c.state[1] == pytest.approx(4.0 * math.cos(2 * 2.0), abs=0.1)


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", [0, 1, 2])
def test_non_finite_measurement_outputs_u_safe_counts_and_recovers(bad, where):
    c = paper_controller(u_safe=0.25)
    inputs = Inputs()
    x = [0.0, 4.0, 0.0]
    for k in range(50):
        step(c, inputs, x, k * DT)
    x_bad = list(x)
    x_bad[where] = bad
    u = step(c, inputs, x_bad, 50 * DT)
    assert u == [0.25] and c.numeric_faults == 1
    steps_before = c.steps
    for k in range(51, 100):
        u = step(c, inputs, x, k * DT)
        assert math.isfinite(u[0]) and u[0] != 0.25
        assert all(math.isfinite(v) for v in c.state + c.nu)
    assert c.numeric_faults == 1 and c.steps == steps_before + 49


class Fragile:
    """Paper agent 1 whose f or g can be broken on demand."""

    n = 3

    def __init__(self) -> None:
        self.inner = paper_agent(1)
        self.f_value: float | None = None
        self.g_value: float | None = None

    def f(self, x):
        return self.inner.f(x) if self.f_value is None else self.f_value

    def g(self, x):
        return self.inner.g(x) if self.g_value is None else self.g_value

    def d(self, x, t):
        return self.inner.d(x, t)


@pytest.mark.parametrize(
    ("attr", "value"),
    [("f_value", 1e308), ("f_value", math.inf), ("g_value", 1e-320), ("f_value", math.nan)],
)
def test_a_law_producing_a_non_finite_u_outputs_u_safe_and_recovers(attr, value):
    model = Fragile()
    c = AgentController(1, model, params(), {2: 1.0}, 1.0, DT, s_d0=0.1, u_safe=-1.0)
    inputs = Inputs()
    inputs.slots = inputs.slots[:1]
    x = [0.0, 4.0, 0.0]
    for k in range(20):
        step(c, inputs, x, k * DT)
    setattr(model, attr, value)
    assert step(c, inputs, x, 20 * DT) == [-1.0]
    assert c.numeric_faults >= 1
    setattr(model, attr, None)
    faults = c.numeric_faults
    for k in range(21, 60):
        u = step(c, inputs, x, k * DT)
        assert math.isfinite(u[0])
    assert c.numeric_faults == faults


def test_a_model_with_g_zero_is_a_counted_fault_not_an_exception():
    model = Fragile()
    c = AgentController(1, model, params(), {2: 1.0}, 1.0, DT, s_d0=0.1, u_safe=0.0)
    inputs = Inputs()
    inputs.slots = inputs.slots[:1]
    step(c, inputs, [0.0, 4.0, 0.0], 0.0)
    model.g_value = 0.0
    assert step(c, inputs, [0.0, 4.0, 0.0], DT) == [0.0]
    assert c.numeric_faults == 1


# --- hold --------------------------------------------------------------------------------------


def test_hold_is_the_brake_formula_and_is_counted_once():
    c = paper_controller()
    model = paper_agent(1)
    inputs = Inputs()
    x = [0.5, 1.0, -2.0]
    step(c, inputs, x, 0.0)
    c.meas[:] = x
    c.sense(DT)
    u = c.hold(DT)
    # u = (-f - d_hat - alpha_2 x_2 - alpha_3 x_3) / g: x_n' = -sum_{k>=2} alpha_k x_k.
    want = (-model.f(x) - c.d_hat[0] - 30.0 * x[1] - 15.0 * x[2]) / model.g(x)
    assert u[0] == pytest.approx(want, rel=1e-12)
    assert c.holding and c.holds == 1
    c.sense(2 * DT)
    c.hold(2 * DT)
    assert c.holds == 1  # one hold episode
    inputs.at(3 * DT)
    c.sense(3 * DT)
    c.act(3 * DT, inputs.slots, inputs.leader)
    assert not c.holding
    law = c.laws[0]
    # The law restarted clean: its first step after the hold has s = 0.
    assert law.s == 0.0


def test_hold_brings_a_moving_double_integrator_to_rest():
    model = double_integrator(m=2, amplitude=0.3)
    c = AgentController(1, model, params(2), {2: 1.0}, 1.0, DT, s_d0=[0.0, 0.0])
    plant = Plant([model], [[0.0, 1.0, 5.0, -2.0]])
    for k in range(4000):
        t = k * DT
        c.meas[:] = plant.x[0]
        c.sense(t)
        u = c.hold(t)
        plant.step(t, [u], DT)
    pos, vel = plant.x[0][0::2], plant.x[0][1::2]
    assert all(abs(v) < 1e-2 for v in vel)  # at rest, the disturbance estimated away
    assert all(math.isfinite(p) for p in pos) and abs(pos[0]) < 1.0


# --- construction ------------------------------------------------------------------------------


def test_constructor_rejects_inconsistent_setups():
    with pytest.raises(ValueError, match="measurement"):
        AgentController(1, paper_agent(1), params(), {2: 1.0}, 1.0, DT, measurement="gps")
    with pytest.raises(ValueError, match="observer"):
        AgentController(1, paper_agent(1), params(), {2: 1.0}, 1.0, DT, measurement="output")
    with pytest.raises(ValueError, match="dt"):
        AgentController(1, paper_agent(1), params(), {2: 1.0}, 1.0, 0.0)
    with pytest.raises(ValueError, match="n = 2"):
        AgentController(1, double_integrator(), params(), {2: 1.0}, 1.0, DT)
    with pytest.raises(ValueError, match="s_d0"):
        AgentController(1, double_integrator(m=3), params(2), {2: 1.0}, 1.0, DT, s_d0=[0.1])
    with pytest.raises(ValueError, match="at least one neighbour"):
        AgentController(1, paper_agent(1), params(), {}, 0.0, DT)


def test_buffers_are_sized_per_axis():
    c = AgentController(7, double_integrator(m=3), params(2), {2: 1.0, 3: 0.5}, 0.0, DT)
    assert (len(c.meas), len(c.state), len(c.nu), len(c.u), len(c.laws)) == (6, 6, 3, 3, 3)
    assert c.neighbour_ids == (2, 3) and c.neighbour_weights == (1.0, 0.5)


def test_reset_reinitialises_the_observers_from_the_next_measurement():
    c = paper_controller()
    inputs = Inputs()
    for k in range(100):
        step(c, inputs, [0.0, 4.0, 0.0], k * DT)
    c.reset()
    assert c.u == [0.0]
    c.meas[:] = [0.0, 4.0, 3.0]
    c.sense(0.1)
    assert c.dobs[0].phi == pytest.approx(0.1 + 3.0)  # phi = s_d(0) + x_n again


# --- no allocation per step --------------------------------------------------------------------


def test_steady_state_step_does_not_allocate():
    """10,000 steps of a paper-case-1 agent with two neighbours, closed loop on its own state."""
    c = paper_controller()
    model = paper_agent(1)
    inputs = Inputs()
    x = [0.0, 4.0, 0.0]  # on the leader at t = 0
    meas, slots, ld = c.meas, inputs.slots, inputs.leader

    def run(k0: int, k1: int) -> None:
        # Forward Euler of the agent's own plant (1): only float temporaries, no containers.
        for k in range(k0, k1):
            t = k * DT
            inputs.at(t)
            meas[0], meas[1], meas[2] = x[0], x[1], x[2]
            c.sense(t)
            u = c.act(t, slots, ld)[0]
            xn_dot = model.f(x) + model.g(x) * u + model.d(x, t)
            x[0], x[1], x[2] = x[0] + DT * x[1], x[1] + DT * x[2], x[2] + DT * xn_dot

    run(0, 2000)  # warm up: caches, the adaptive phases, the history rings
    tracemalloc.start()
    try:
        run(2000, 2001)
        start, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        run(2001, 12001)
        end, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert c.numeric_faults == 0 and abs(x[0] - 2.0 * math.sin(2.0 * 12.0)) < 0.05
    print(f"tracemalloc: net {end - start} B, peak {peak - start} B")
    assert end - start <= 64
    assert peak - start <= 2048


def _saturated_double_integrator_run(apply_limited: bool, limit: float = 0.5) -> list[float]:
    """A double integrator far from its leader, its actuator limited to |u| <= limit."""
    c = AgentController(1, double_integrator(1), params(2), {}, 1.0, DT, s_d0=0.0)
    leader = LeaderSlot(2)
    x = [5.0, 0.0]
    d_hats = []
    for k in range(3000):
        t = k * DT
        leader.y[0], leader.y[1], leader.y[2] = 0.0, 0.0, 0.0
        leader.stamp, leader.valid = t, True
        c.meas[0], c.meas[1] = x
        c.sense(t)
        u = c.act(t, [], leader)[0]
        applied = min(max(u, -limit), limit)
        if apply_limited:
            c.apply_limited([applied])
            assert c.u[0] == applied
        x = [x[0] + DT * x[1] + 0.5 * DT * DT * applied, x[1] + DT * applied]
        d_hats.append(c.d_hat[0])
    return d_hats


def test_an_applied_limit_is_not_read_as_a_disturbance():
    # No disturbance acts: the observer must say so while the actuator limit holds u back.
    # Told what was applied it does (anti-windup); fed the law's own u it winds up and
    # reports the limit as a disturbance of the size of what was cut off.
    with_limit = _saturated_double_integrator_run(apply_limited=True)
    without = _saturated_double_integrator_run(apply_limited=False)
    assert max(abs(d) for d in with_limit[500:]) < 0.05
    assert max(abs(d) for d in without[500:]) > 1.0


def test_apply_limited_is_a_no_op_when_nothing_was_limited():
    c = paper_controller()
    inputs = Inputs()
    step(c, inputs, [1.0, 0.2, 0.0], 0.0)
    phi, u = c.dobs[0].phi, list(c.u)
    c.apply_limited(list(u))
    assert c.dobs[0].phi == phi and c.u == u
