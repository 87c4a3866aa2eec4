"""Consensus errors (15)/(45), the barrier law (19)-(25) and the linear baseline."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.consensus import (
    BarrierConsensusLaw,
    ConsensusErrors,
    LinearConsensusLaw,
    _taylor_at,
    _taylor_in_place_loop,
    sig,
    taylor_copy,
    taylor_in_place,
)
from firmware_py.params import ControllerParams
from firmware_py.signals import LeaderSlot, NeighbourSlot
from sitl.models import paper_agent

N = 3
DT = 1e-3
TABLE1 = {"alpha": [40.0, 30.0, 15.0], "beta_n": 0.5}


def params(**changes) -> ControllerParams:
    table = dict(TABLE1)
    # These pin the paper's sampling (forward Euler, tanh): issue 17 made another the default.
    table["discretisation"] = "paper"
    table.update(changes)
    return ControllerParams.from_mapping(N, table)


def neighbour(agent_id: int, weight: float, x, nu: float, stamp: float = 0.0) -> NeighbourSlot:
    slot = NeighbourSlot(agent_id, weight, len(x))
    slot.x[:] = x
    slot.nu[0] = nu
    slot.stamp = stamp
    slot.valid = True
    return slot


def leader(y, stamp: float = 0.0) -> LeaderSlot:
    slot = LeaderSlot(len(y) - 1)
    slot.y[:] = y
    slot.stamp = stamp
    slot.valid = True
    return slot


def errors_at(errors: ConsensusErrors, x, slots, ld: LeaderSlot, now: float) -> list[float]:
    """One call of the errors (the agent's own nu is not used by these modes)."""
    return errors.update(x, 0.0, slots, ld, now)


def law_step(law, now, x, f, g, d_hat, s_d, slots, ld) -> float:
    return law.update(now, x, f, g, d_hat, s_d, 0.0, slots, ld)


# --- (15): the consensus errors by hand --------------------------------------------------------


def test_consensus_errors_by_hand_on_a_small_graph():
    # Agent i: neighbours j=2 (a=1) and j=5 (a=2), leader link b=1.5.
    x = [1.0, 2.0, 3.0]
    s2 = neighbour(2, 1.0, [0.5, 1.0, 1.0], nu=0.0)
    s5 = neighbour(5, 2.0, [2.0, 0.0, -1.0], nu=0.0)
    ld = leader([0.2, 0.3, 0.4, 0.5])
    errors = ConsensusErrors(N, b=1.5, degree=4.5, compensation="none")
    e = errors_at(errors, x, [s2, s5], ld, now=0.0)
    want = [
        1 * (1.0 - 0.5) + 2 * (1.0 - 2.0) + 1.5 * (1.0 - 0.2),  # e
        1 * (2.0 - 1.0) + 2 * (2.0 - 0.0) + 1.5 * (2.0 - 0.3),  # e'
        1 * (3.0 - 1.0) + 2 * (3.0 + 1.0) + 1.5 * (3.0 - 0.4),  # e''
    ]
    assert e == pytest.approx(want, rel=1e-15)
    assert e is errors.e  # the preallocated buffer


def test_invalid_slots_and_b_zero_leave_their_terms_out():
    x = [1.0, 0.0, 0.0]
    never = NeighbourSlot(3, 1.0, N)  # never filled
    s2 = neighbour(2, 1.0, [0.25, 0.0, 0.0], nu=0.0)
    ld = leader([100.0, 0.0, 0.0, 0.0])
    e = errors_at(
        ConsensusErrors(N, b=0.0, degree=2.0, compensation="none"), x, [s2, never], ld, now=0.0
    )
    assert e == [0.75, 0.0, 0.0]


def test_consensus_errors_read_their_own_axis():
    # m = 2, n = 2: x = [x_a0, x_a0', x_a1, x_a1'].
    slot = NeighbourSlot(2, 1.0, 2, m=2)
    slot.x[:] = [1.0, 2.0, 10.0, 20.0]
    slot.nu[:] = [0.0, 0.0]
    slot.valid = True
    slot.stamp = 0.0
    ld = LeaderSlot(2, m=2)
    ld.y[:] = [0.0, 0.0, 0.0, 5.0, 6.0, 0.0]
    ld.valid = True
    ld.stamp = 0.0
    e1 = errors_at(
        ConsensusErrors(2, b=1.0, degree=2.0, axis=1, compensation="none"),
        [11.0, 21.0],
        [slot],
        ld,
        0.0,
    )
    assert e1 == [(11.0 - 10.0) + (11.0 - 5.0), (21.0 - 20.0) + (21.0 - 6.0)]


# --- sig -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("v", "beta", "want"),
    [
        (8.0, 1 / 3, 2.0),
        (-8.0, 1 / 3, -2.0),
        (0.0, 0.25, 0.0),
        (16.0, 0.25, 2.0),
        (-0.25, 0.5, -0.5),
        (-3.0, 1.0, -3.0),
    ],
)
def test_sig_is_sgn_times_abs_power(v, beta, want):
    assert sig(v, beta) == pytest.approx(want, rel=1e-15)


@given(st.floats(-1e6, 1e6), st.floats(0.05, 1.0))
def test_sig_is_odd_monotone_and_real(v, beta):
    s = sig(v, beta)
    assert isinstance(s, float) and math.isfinite(s)
    assert sig(-v, beta) == -s
    assert abs(s) == pytest.approx(abs(v) ** beta, rel=1e-12)
    assert math.copysign(1.0, s) == math.copysign(1.0, v) or v == 0.0


# --- the laws feedback-linearise --------------------------------------------------------------

state = st.lists(st.floats(-2.0, 2.0), min_size=N, max_size=N)
small = st.floats(-3.0, 3.0)


def en_of(law, model, x, u, slots, ld) -> float:
    """e^(n) of (59) with d = 0 and each neighbour's nu_j its true x_{j,n}'."""
    xn_dot = model.f(x) + model.g(x) * u
    b = law.b
    return sum(s.weight * (xn_dot - s.nu[0]) for s in slots) + b * (xn_dot - ld.y[N])


@settings(max_examples=150)
@given(
    state,
    state,
    state,
    st.lists(small, min_size=N + 1, max_size=N + 1),
    small,
    small,
    st.sampled_from([1, 2, 3, 4]),
    st.sampled_from([0.0, 1.0, 2.5]),
)
def test_linear_law_feedback_linearises(x, x2, x3, y, nu2, nu3, index, b):
    model = paper_agent(index)
    law = LinearConsensusLaw(params(law="linear", compensation="none"), [1.0, 0.5], b, DT)
    slots = [neighbour(2, 1.0, x2, nu2), neighbour(3, 0.5, x3, nu3)]
    ld = leader(y)
    u = law_step(law, 0.0, x, model.f(x), model.g(x), 0.0, 0.0, slots, ld)
    e = law.errors.e
    want = -sum(a * ek for a, ek in zip(law.params.alpha, e, strict=True))
    # e^(n) = -sum alpha_k e^(k-1): a linear chain with the Hurwitz polynomial of alpha.
    assert en_of(law, model, x, u, slots, ld) == pytest.approx(want, rel=1e-9, abs=1e-9)


@settings(max_examples=150)
@given(
    state,
    state,
    state,
    st.lists(small, min_size=N + 1, max_size=N + 1),
    small,
    small,
    st.sampled_from([1, 2, 3, 4]),
    st.floats(-2.0, 2.0),
)
def test_barrier_law_first_step_gives_en_equal_minus_chi_plus_d_mismatch(
    x, x2, x3, y, nu2, nu3, index, d_hat
):
    # (60): e^(n) = D (d_i - d_hat_i) - sum a_ij (d_j - d_hat_j) - chi + u_s, with u_s(0) = 0.
    model = paper_agent(index)
    law = BarrierConsensusLaw(params(compensation="none"), [1.0, 0.5], 1.0, DT)
    slots = [neighbour(2, 1.0, x2, nu2), neighbour(3, 0.5, x3, nu3)]
    ld = leader(y)
    u = law_step(law, 0.0, x, model.f(x), model.g(x), d_hat, 0.1, slots, ld)
    e = law.errors.e
    chi = sum(
        a * sig(ek, bk) for a, ek, bk in zip(law.params.alpha, e, law.params.beta, strict=True)
    )
    assert law.chi == pytest.approx(chi, rel=1e-12, abs=1e-12)  # (20)
    assert law.u_s == 0.0 and law.s == 0.0
    # With the true d_i equal to d_hat: x_n' = f + g u + d_hat.
    xn_dot = model.f(x) + model.g(x) * u + d_hat
    en = sum(s.weight * (xn_dot - s.nu[0]) for s in slots) + 1.0 * (xn_dot - ld.y[N])
    assert en == pytest.approx(-chi, rel=1e-9, abs=1e-9)


def test_barrier_law_s_is_the_difference_of_h_24_25_and_drives_u_s_21():
    p = params(compensation="none")
    law = BarrierConsensusLaw(p, [1.0], 1.0, DT)
    model = paper_agent(1)
    ld = leader([0.0, 0.0, 0.0, 0.0])
    s2 = neighbour(2, 1.0, [0.0, 0.0, 0.0], nu=0.0)
    xs = [[0.1, 0.0, 0.0], [0.1, 0.01, -0.02]]
    sds = [0.1, 0.09]
    hs, chis = [], []
    for x, sd in zip(xs, sds, strict=True):
        law_step(law, 0.0, x, model.f(x), model.g(x), 0.0, sd, [s2], ld)
        e = law.errors.e
        chis.append(law.chi)
        hs.append(e[N - 1] + (DT * chis[0] if len(chis) == 2 else 0.0) + sd)
    s = (hs[1] - hs[0]) / DT  # (25)
    assert law.s == pytest.approx(s, rel=1e-12)
    k_s = p.K0[0] + p.K[0] * abs(s) * DT  # first adaptive step of (22)
    assert law.u_s == pytest.approx(-DT * k_s * math.tanh(p.a * s), rel=1e-12)  # (21)


def test_laws_need_a_neighbour_or_a_leader_link():
    for cls in (BarrierConsensusLaw, LinearConsensusLaw):
        with pytest.raises(ValueError, match="at least one neighbour"):
            cls(params(), [], 0.0, DT)


def test_a_lost_neighbour_drops_out_of_the_degree():
    # Only valid slots count in D = sum a_ij + b_i (bus.agent_node drops a lost edge).
    law = LinearConsensusLaw(params(law="linear", compensation="none"), [1.0, 1.0], 1.0, DT)
    x = [0.5, 0.0, 0.0]
    ld = leader([0.0, 0.0, 0.0, 0.0])
    live = neighbour(2, 1.0, [0.5, 0.0, 0.0], nu=0.0)
    lost = NeighbourSlot(3, 1.0, N)
    u = law_step(law, 0.0, x, 0.0, 1.0, 0.0, 0.0, [live, lost], ld)
    assert u == pytest.approx(-40.0 * 0.5 / 2.0)  # D = 2, e = b (x - y0) = 0.5


# --- delay compensation: "predict" ---------------------------------------------------------------


def poly_state(coeffs: list[float], t: float, order: int) -> list[float]:
    """[p(t), p'(t), ..., p^(order)(t)] of p(t) = sum c_k t^k."""
    out = []
    c = list(coeffs)
    for _ in range(order + 1):
        out.append(sum(ck * t**k for k, ck in enumerate(c)))
        c = [k * ck for k, ck in enumerate(c)][1:] or [0.0]
    return out


@settings(max_examples=100)
@given(
    st.lists(st.floats(-3.0, 3.0), min_size=N + 1, max_size=N + 1),
    st.floats(0.0, 0.2),
    st.floats(0.0, 5.0),
)
def test_predict_is_exact_for_a_neighbour_on_a_polynomial_of_degree_n(coeffs, tau, now):
    # Position a cubic (n = 3): nu_j = p''' is constant, so the chain of integrators is exact.
    past = poly_state(coeffs, now - tau, N)
    present = poly_state(coeffs, now, N)
    x = [0.3, -0.2, 0.1]
    comp = ConsensusErrors(N, b=0.0, degree=1.0, compensation="predict")
    truth = ConsensusErrors(N, b=0.0, degree=1.0, compensation="none")
    e = list(
        errors_at(
            comp, x, [neighbour(2, 1.0, past[:N], past[N], stamp=now - tau)], LeaderSlot(N), now
        )
    )
    e_true = errors_at(
        truth, x, [neighbour(2, 1.0, present[:N], present[N], stamp=now)], LeaderSlot(N), now
    )
    assert e == pytest.approx(e_true, rel=1e-9, abs=1e-9)


@settings(max_examples=100)
@given(st.lists(st.floats(-3.0, 3.0), min_size=N + 1, max_size=N + 1), st.floats(0.0, 0.2))
def test_predict_is_exact_for_the_leader_on_a_polynomial_of_degree_n(coeffs, tau):
    now = 1.0
    comp = ConsensusErrors(N, b=2.0, degree=2.0, compensation="predict")
    e = list(
        errors_at(comp, [0.0] * N, [], leader(poly_state(coeffs, now - tau, N), now - tau), now)
    )
    want = [-2.0 * v for v in poly_state(coeffs, now, N)[:N]]
    assert e == pytest.approx(want, rel=1e-9, abs=1e-9)


def test_predict_error_is_the_first_neglected_taylor_term():
    # p = t^4 is one order too many: the position is short by exactly tau^4 (p''''/4! = 1).
    tau, now = 0.1, 0.5
    past = poly_state([0, 0, 0, 0, 1.0], now - tau, N)
    comp = ConsensusErrors(N, b=0.0, degree=1.0, compensation="predict")
    e = errors_at(
        comp, [0.0] * N, [neighbour(2, 1.0, past[:N], past[N], stamp=now - tau)], LeaderSlot(N), now
    )
    assert -e[0] == pytest.approx(now**4 - tau**4, rel=1e-12)


def test_predict_is_a_no_op_when_the_stamp_is_now():
    x = [0.3, -0.2, 0.1]
    slot_args = (2, 1.0, [1.0, 2.0, 3.0], 4.0)
    comp = ConsensusErrors(N, b=1.0, degree=2.0, compensation="predict")
    none = ConsensusErrors(N, b=1.0, degree=2.0, compensation="none")
    ld = [0.5, 0.6, 0.7, 0.8]
    e = list(errors_at(comp, x, [neighbour(*slot_args, stamp=2.0)], leader(ld, 2.0), 2.0))
    assert e == errors_at(none, x, [neighbour(*slot_args, stamp=2.0)], leader(ld, 2.0), 2.0)
    # A stamp in the future (clock skew) is not extrapolated backwards either.
    e_future = errors_at(comp, x, [neighbour(*slot_args, stamp=2.5)], leader(ld, 2.5), 2.0)
    assert e_future == e


def test_predict_does_not_modify_the_slot():
    slot = neighbour(2, 1.0, [1.0, 2.0, 3.0], 4.0, stamp=0.0)
    errors_at(
        ConsensusErrors(N, 0.0, 1.0, compensation="predict"), [0.0] * N, [slot], LeaderSlot(N), 0.1
    )
    assert slot.x == [1.0, 2.0, 3.0] and slot.nu == [4.0]


@pytest.mark.parametrize("name", ["none", "predict", "observer"])
@pytest.mark.parametrize("cls", [BarrierConsensusLaw, LinearConsensusLaw])
def test_law_compensation_setting_reaches_the_errors(cls, name):
    law = cls(params(compensation=name), [1.0], 0.0, DT)
    assert law.errors.compensation == name
    # The default compensates (the paper's uncompensated law is opt-in, "none").
    assert cls(params(), [1.0], 0.0, DT).errors.compensation != "none"


def test_observer_mode_uses_the_neighbours_leader_estimate_predicted_to_now():
    # A neighbour sampled 5 steps late that sends its leader estimate v (y0..y0^(n+1) of a
    # polynomial of degree n+1): the error compares the agent's *current* state with v
    # predicted to now, which Taylor does exactly for that degree.
    q = [0.4, -0.3, 0.2, 0.1, 0.05]
    delay, w = 5, 2.0
    obs = ConsensusErrors(N, b=0.0, degree=w, compensation="observer")
    checked = 0
    for k in range(60):
        now = k * DT
        x = [math.sin(now), math.cos(now), -math.sin(now)]
        stamp = max(0, k - delay) * DT
        slot = neighbour(2, w, [9.0, 9.0, 9.0], nu=9.0, stamp=stamp)  # its x is not used
        slot.v[:] = poly_state(q, stamp, N + 1)
        slot.v_valid = True
        e = obs.update(x, 0.0, [slot], LeaderSlot(N), now)
        if k >= delay:
            v_now = poly_state(q, now, N + 1)
            assert e == pytest.approx([w * (x[m] - v_now[m]) for m in range(N)], abs=1e-12)
            assert obs.nu_sum == pytest.approx(w * v_now[N], abs=1e-12)
            checked += 1
    assert checked == 55


def test_observer_mode_uses_a_fresh_sample_as_it_is():
    # stamp == now: the paper's law, whatever the neighbour's leader estimate says.
    obs = ConsensusErrors(N, b=0.0, degree=1.0, compensation="observer")
    slot = neighbour(2, 1.0, [0.5, 1.0, 1.0], nu=0.25, stamp=1.0)
    slot.v[:] = [7.0] * (N + 2)
    slot.v_valid = True
    e = obs.update([1.0, 2.0, 3.0], 0.0, [slot], LeaderSlot(N), now=1.0)
    assert e == [0.5, 1.0, 2.0]
    assert obs.nu_sum == 0.25


def test_leader_estimate_has_the_leader_as_fixed_point_on_a_delayed_ring():
    # Ring 1-2-3-4-1, b = (1, 1, 0, 0), every link 3 steps late, a polynomial leader of
    # degree n+1: the Jacobi sweep converges to v_i = y0 for every agent (Lemma 1).
    q = [0.3, 0.2, -0.1, 0.05, 0.01]
    ids = [1, 2, 3, 4]
    nbrs = {1: [2, 4], 2: [1, 3], 3: [2, 4], 4: [3, 1]}
    b = {1: 1.0, 2: 1.0, 3: 0.0, 4: 0.0}
    est = {i: ConsensusErrors(N, b[i], 2.0 + b[i], compensation="observer") for i in ids}
    v = {i: [0.0] * (N + 2) for i in ids}
    valid = {i: False for i in ids}
    history: list[dict] = []
    delay = 3
    for k in range(400):
        now = k * DT
        old = history[k - delay] if k >= delay else None
        t_ref = max(0.0, now - delay * DT)
        ld = leader(poly_state(q, t_ref, N), stamp=t_ref)
        for i in ids:
            slots = []
            if old is not None:
                for j in nbrs[i]:
                    if old["valid"][j]:
                        s = neighbour(j, 1.0, [0.0] * N, 0.0, stamp=old["t"])
                        s.v[:] = old["v"][j]
                        s.v_valid = True
                        slots.append(s)
            valid[i] = est[i].leader_estimate(slots, ld, now, v[i]) or valid[i]
        history.append({"t": now, "v": {i: list(v[i]) for i in ids}, "valid": dict(valid)})
    y_now = poly_state(q, 399 * DT, N + 1)
    for i in ids:
        assert valid[i]
        assert v[i][: N + 1] == pytest.approx(y_now[: N + 1], abs=1e-6)


# --- the unrolled fast paths equal the generic code bit for bit ------------------------------

finite = st.floats(-50.0, 50.0, allow_nan=False)


def bits(values) -> list[str]:
    """Exact representation (float.hex tells -0.0 from 0.0)."""
    return [float(v).hex() for v in values]


@settings(max_examples=200)
@given(
    st.lists(finite, min_size=7, max_size=7),
    st.integers(1, 7),
    st.floats(0.0, 0.3),
)
def test_unrolled_taylor_equals_the_loop(values, length, tau):
    ref = list(values)
    _taylor_in_place_loop(ref, length, tau)
    fast = list(values)
    taylor_in_place(fast, length, tau)
    assert bits(fast) == bits(ref)
    # taylor_copy from an offset block into another buffer: the same numbers, source intact.
    at = 7 - length
    src = [0.0] * at + list(values[:length])
    dst = [1.0] * (length + 2)
    taylor_copy(src, at, dst, 2, length, tau)
    in_place = list(values[:length])
    _taylor_in_place_loop(in_place, length, tau)
    assert bits(dst[2:]) == bits(in_place)
    assert dst[:2] == [1.0, 1.0]
    assert src[at:] == list(values[:length])
    for k in range(length):
        assert _taylor_at(values, length, tau, k).hex() == in_place[k].hex()


def _random_inputs(draw_rng, axis: int, m: int, with_leader: bool):
    """Slots and a leader with a mix of fresh, delayed, invalid and estimate-less samples."""
    slots = []
    for j, w in ((2, 1.0), (3, 0.5), (5, 2.0)):
        s = NeighbourSlot(j, w, N, m)
        s.x[:] = [draw_rng.uniform(-3, 3) for _ in s.x]
        s.nu[:] = [draw_rng.uniform(-3, 3) for _ in s.nu]
        s.v[:] = [draw_rng.uniform(-3, 3) for _ in s.v]
        s.v_valid = draw_rng.random() < 0.7
        s.valid = draw_rng.random() < 0.9
        slots.append(s)
    ld = LeaderSlot(N, m)
    ld.y[:] = [draw_rng.uniform(-3, 3) for _ in ld.y]
    ld.valid = with_leader
    return slots, ld


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(["none", "predict", "observer"]),
    st.sampled_from([0.0, 1.5]),
    st.sampled_from([(0, 1), (1, 2)]),
    st.integers(0, 2**32 - 1),
)
def test_n3_update_and_leader_estimate_equal_the_generic_code(comp, b, axis_m, seed):
    import random

    axis, m = axis_m
    rng = random.Random(seed)
    fast = ConsensusErrors(N, b, 3.5 + b, axis, comp, DT)
    ref = ConsensusErrors(N, b, 3.5 + b, axis, comp, DT)
    slots, ld = _random_inputs(rng, axis, m, with_leader=b > 0.0)
    out_fast = [0.0] * ((N + 2) * m)
    out_ref = [0.0] * ((N + 2) * m)
    now = 1.0
    for _ in range(40):
        # Mostly one step on (lockstep), sometimes a skipped period; stamps now or late.
        now += DT if rng.random() < 0.8 else 3 * DT
        for s in slots:
            s.stamp = now if rng.random() < 0.5 else now - rng.choice([0.5, 1.0, 7.0]) * DT
            s.x[rng.randrange(len(s.x))] += rng.uniform(-0.1, 0.1)
            s.nu[axis] += rng.uniform(-0.1, 0.1)
            s.v[rng.randrange(len(s.v))] += rng.uniform(-0.1, 0.1)
        ld.stamp = now if rng.random() < 0.5 else now - rng.choice([1.0, 5.0]) * DT
        ld.y[rng.randrange(len(ld.y))] += rng.uniform(-0.1, 0.1)
        x = [rng.uniform(-3, 3) for _ in range(N)]
        e_fast = list(fast._update_n3(x, slots, ld, now))
        e_ref = list(ref._update_any(x, slots, ld, now))
        assert bits(e_fast) == bits(e_ref)
        for name in ("e_top_prev", "nu_sum", "nu_change", "deg_now", "y0n", "step_dt"):
            assert getattr(fast, name).hex() == getattr(ref, name).hex(), name
        ok_fast = fast._leader_estimate_n3(slots, ld, now, out_fast)
        ok_ref = ref._leader_estimate_any(slots, ld, now, out_ref)
        assert ok_fast == ok_ref
        assert bits(out_fast) == bits(out_ref)
        assert fast.top_rate.hex() == ref.top_rate.hex()


def test_update_dispatches_to_the_unrolled_path_for_n3_only():
    calls = []

    class Spy(ConsensusErrors):
        __slots__ = ()

        def _update_n3(self, *args):
            calls.append("n3")
            return super()._update_n3(*args)

        def _update_any(self, *args):
            calls.append("any")
            return super()._update_any(*args)

    ld = leader([0.0, 0.0, 0.0, 0.0])
    Spy(3, 1.0, 1.0).update([0.0] * 3, 0.0, [], ld, 0.0)
    Spy(2, 1.0, 1.0).update([0.0] * 2, 0.0, [], leader([0.0, 0.0, 0.0]), 0.0)
    assert calls == ["n3", "any"]


@settings(max_examples=100)
@given(st.lists(st.sampled_from([0.0, -0.0, 1e-9, -1e-9, 0.3, -2.5, 7.0]), min_size=N, max_size=N))
def test_barrier_law_chi_is_the_sum_of_alpha_sig_20(e_values):
    # x - leader = e with b = 1 and no neighbour: chi must be sum alpha_k sig(e_k)^beta_k
    # summed in k order, bit for bit (sig is inlined in the law).
    p = params()
    law = BarrierConsensusLaw(p, [], 1.0, DT)
    ld = leader([0.0] * (N + 1))
    law_step(law, 0.0, list(e_values), 0.0, 1.0, 0.0, 0.0, [], ld)
    chi = 0.0
    for k in range(N):
        chi += p.alpha[k] * sig(law.errors.e[k], p.beta[k])
    assert law.chi.hex() == chi.hex()
