"""Tests for bus.faults: statistics against the documented models, determinism, validation, CLI.

Statistical tolerances are 4 standard errors of the estimator for the sample
size used (or a Kolmogorov-Smirnov bound at p ~ 1e-4), so they follow from the
model, not from a run that happened to pass.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.faults import FaultPlan, FaultSpec, cli_faults, parse_duration, parse_fraction

N = 20_000
SIGMAS = 4.0
KS_COEFF = 2.23  # sqrt(-ln(1e-4 / 2) / 2): KS critical value times sqrt(n) at p ~ 1e-4


def channel(tables: list[dict], seed: int = 7, sender: int = 1, receiver: int = 2):
    return FaultPlan.from_config(tables, seed).link(sender, receiver)


def delays_of(tables: list[dict], n: int = N, seed: int = 7) -> list[float]:
    """Injected delay of n messages, each submitted at t = 0 and popped alone, so it is exact."""
    link = channel(tables, seed)
    out = []
    for k in range(n):
        link.submit(0.0, b"%d" % k)
        due = link.next_due
        assert link.pop_due(due) == [b"%d" % k]
        out.append(due)
    return out


def losses_of(tables: list[dict], n: int = N, seed: int = 7) -> list[bool]:
    """Per message: was it lost? (no delay configured, so a message is due when submitted)."""
    link = channel(tables, seed)
    out = []
    for k in range(n):
        t = k * 1e-3
        link.submit(t, b"m")
        out.append(len(link.pop_due(t)) == 0)
    return out


def trace(link, n: int = 2000, dt: float = 1e-3) -> list[tuple[int, tuple[bytes, ...]]]:
    """What arrives at each step of a fixed-rate loop."""
    out = []
    for k in range(n):
        link.submit(k * dt, b"%d" % k)
        out.append((k, tuple(link.pop_due(k * dt))))
    return out


def mean_sd(xs: list[float]) -> tuple[float, float]:
    mean = math.fsum(xs) / len(xs)
    return mean, math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (len(xs) - 1))


def ks_statistic(xs: list[float], cdf) -> float:
    xs = sorted(xs)
    n = len(xs)
    return max(max((i + 1) / n - cdf(x), cdf(x) - i / n) for i, x in enumerate(xs))


def run_lengths(flags: list[bool]) -> list[int]:
    runs, current = [], 0
    for flag in flags:
        if flag:
            current += 1
        elif current:
            runs.append(current)
            current = 0
    return runs


# ---------------------------------------------------------------------------
# Delay models

LATENCY_MS = 5.0
JITTER_MS = 2.0


def _uniform_moments(j: float) -> tuple[float, float, float]:
    return j / 2, j / math.sqrt(12), j**4 / 80  # mean, sd, 4th central moment


def _half_normal_moments(j: float) -> tuple[float, float, float]:
    c = math.sqrt(2 / math.pi)
    m1, m2, m3, m4 = j * c, j**2, 2 * j**3 * c, 3 * j**4
    mu4 = m4 - 4 * m1 * m3 + 6 * m1**2 * m2 - 3 * m1**4
    return m1, math.sqrt(m2 - m1**2), mu4


@pytest.mark.parametrize(
    ("model", "moments", "cdf"),
    [
        ("uniform", _uniform_moments, lambda x, j: min(max(x / j, 0.0), 1.0)),
        ("normal", _half_normal_moments, lambda x, j: math.erf(max(x, 0.0) / (j * math.sqrt(2)))),
    ],
)
def test_jitter_distribution_mean_sd_min_and_shape(model, moments, cdf):
    table = {"latency_ms": LATENCY_MS, "jitter_ms": JITTER_MS, "jitter": model}
    delays = delays_of([table])
    latency, j = LATENCY_MS / 1e3, JITTER_MS / 1e3
    jitter = [d - latency for d in delays]
    mean, sd = mean_sd(jitter)
    true_mean, true_sd, mu4 = moments(j)
    assert FaultSpec.from_table(table).jitter_mean_s == pytest.approx(true_mean)

    assert abs(mean - true_mean) < SIGMAS * true_sd / math.sqrt(N)
    sd_stderr = math.sqrt((mu4 - true_sd**4) / N) / (2 * true_sd)
    assert abs(sd - true_sd) < SIGMAS * sd_stderr
    # latency is the floor; P(no sample within the 0.1% quantile) = 0.999**N ~ 2e-9
    assert min(delays) >= latency - 1e-12
    assert min(jitter) < {"uniform": 1e-3 * j, "normal": 1.26e-3 * j}[model]
    assert ks_statistic(jitter, lambda x: cdf(x, j)) < KS_COEFF / math.sqrt(N)


def test_pareto_jitter_has_the_configured_mean_and_lomax_shape():
    shape = 3.0
    delays = delays_of([{"latency_ms": 1.0, "jitter_ms": JITTER_MS, "jitter": "pareto"}])
    j = JITTER_MS / 1e3
    scale = j * (shape - 1)
    jitter = [d - 1e-3 for d in delays]
    mean, _ = mean_sd(jitter)
    true_sd = math.sqrt(scale**2 * shape / ((shape - 1) ** 2 * (shape - 2)))  # sqrt(3) j
    assert abs(mean - j) < SIGMAS * true_sd / math.sqrt(N)
    assert min(jitter) >= -1e-12
    assert max(jitter) > 10 * j  # heavy tail: P(J > 10 j) = (1 + 5)**-3, ~93 expected in N
    lomax_cdf = lambda x: 1 - (1 + max(x, 0.0) / scale) ** -shape  # noqa: E731
    assert ks_statistic(jitter, lomax_cdf) < KS_COEFF / math.sqrt(N)


def test_pareto_shape_changes_the_tail_not_the_mean():
    table = {"jitter_ms": JITTER_MS, "jitter": "pareto", "pareto_shape": 6.0}
    jitter = delays_of([table])
    shape, j = 6.0, JITTER_MS / 1e3
    true_sd = j * (shape - 1) * math.sqrt(shape / ((shape - 1) ** 2 * (shape - 2)))
    mean, _ = mean_sd(jitter)
    assert abs(mean - j) < SIGMAS * true_sd / math.sqrt(N)


def test_fixed_latency_without_jitter_is_exact_and_counted():
    link = channel([{"latency_ms": 5}])
    link.submit(1.0, b"a")
    assert link.next_due == pytest.approx(1.005, abs=1e-12)
    assert link.pop_due(1.004) == ()
    assert link.pop_due(1.005) == [b"a"]
    assert link.next_due == math.inf
    c = link.counters
    assert (c.submitted, c.delivered, c.delayed) == (1, 1, 1)
    assert c.max_delay == pytest.approx(0.005) and c.mean_delay == pytest.approx(0.005)


def test_pop_due_returns_messages_in_due_order():
    link = channel([{"latency_ms": 1, "jitter_ms": 50}])
    for k in range(200):
        link.submit(k * 1e-3, b"%d" % k)
    dues = []
    while link.pending:
        due = link.next_due
        dues.append(due)
        assert len(link.pop_due(due)) >= 1
    assert dues == sorted(dues)
    assert link.counters.out_of_order > 0  # 50 ms of jitter on a 1 ms stream must reorder


# ---------------------------------------------------------------------------
# Loss models


def test_bernoulli_loss_rate():
    loss = 0.1
    lost = losses_of([{"loss": loss}])
    rate = sum(lost) / N
    assert abs(rate - loss) < SIGMAS * math.sqrt(loss * (1 - loss) / N)


def test_gilbert_elliott_burst_length_and_stationary_loss():
    loss, burst_len, n = 0.2, 4.0, 40_000
    lost = losses_of([{"loss": loss, "loss_model": "gilbert_elliott", "burst_len": burst_len}], n)
    r = 1 / burst_len
    p = loss * r / (1 - loss)
    # losses are Markov-correlated: var of the mean = pi(1-pi)/n * (1+lam)/(1-lam), lam = 1-p-r
    lam = 1 - p - r
    rate = sum(lost) / n
    assert abs(rate - loss) < SIGMAS * math.sqrt(loss * (1 - loss) / n * (1 + lam) / (1 - lam))
    runs = run_lengths(lost)
    burst_sd = math.sqrt(1 - r) / r  # geometric run length
    assert abs(sum(runs) / len(runs) - burst_len) < SIGMAS * burst_sd / math.sqrt(len(runs))
    # a Bernoulli model with the same rate would have mean run 1/(1-loss) = 1.25
    assert sum(runs) / len(runs) > 2.5


def test_gilbert_elliott_explicit_chain_stationary_loss():
    p, r, lg, lb, n = 0.05, 0.2, 0.02, 0.7, 40_000
    table = {"loss_model": "gilbert_elliott", "p": p, "r": r, "loss_good": lg, "loss_bad": lb}
    spec = FaultSpec.from_table(table)
    pi_bad = p / (p + r)
    expected = (1 - pi_bad) * lg + pi_bad * lb
    assert spec.loss == pytest.approx(expected)
    lost = losses_of([table], n)
    lam = 1 - p - r
    var = expected * (1 - expected) + 2 * (lb - lg) ** 2 * pi_bad * (1 - pi_bad) * lam / (1 - lam)
    assert abs(sum(lost) / n - expected) < SIGMAS * math.sqrt(var / n)


def test_loss_of_one_drops_everything_and_zero_nothing():
    assert all(losses_of([{"loss": 1.0}], 1000))
    assert not any(losses_of([{"loss": 0.0, "latency_ms": 0}], 1000))


# ---------------------------------------------------------------------------
# Duplication and reordering


def test_duplicate_rate_and_copies():
    dup = 0.1
    link = channel([{"duplicate": dup}])
    copies = 0
    for k in range(N):
        link.submit(k, b"%d" % k)
        got = link.pop_due(k)
        assert got in ([b"%d" % k], [b"%d" % k] * 2)
        copies += len(got) - 1
    assert abs(copies / N - dup) < SIGMAS * math.sqrt(dup * (1 - dup) / N)
    c = link.counters
    assert c.duplicated == copies and c.delivered == N + copies and c.dropped == 0


def test_duplicate_copy_has_its_own_jitter():
    link = channel([{"duplicate": 1.0, "latency_ms": 10, "jitter_ms": 5}])
    link.submit(0.0, b"x")
    first = link.next_due
    assert link.pop_due(first) == [b"x"]
    second = link.next_due
    assert link.pop_due(second) == [b"x"]
    assert 0.010 <= first < second <= 0.015


def test_reorder_holds_a_message_behind_the_next_one():
    reorder = 0.2
    link = channel([{"reorder": reorder}])
    delivered: list[int] = []
    for k in range(N):
        link.submit(float(k), b"%d" % k)
        delivered += [int(p) for p in link.pop_due(float(k))]
    held_at_end = link.pending
    assert sorted(delivered) == list(range(N - held_at_end))
    swaps = [i for i in range(len(delivered) - 1) if delivered[i] > delivered[i + 1]]
    for i in swaps:  # every inversion is an adjacent swap (k+1, k)
        assert delivered[i] == delivered[i + 1] + 1
    assert len(swaps) == link.counters.reordered - held_at_end
    assert link.counters.out_of_order == len(swaps)
    # held indicator is a Markov chain: P(hold | none held) = r, P(hold | one held) = 0
    pi = reorder / (1 + reorder)
    lam = -reorder
    stderr = math.sqrt(pi * (1 - pi) / N * (1 + lam) / (1 - lam))
    assert abs(link.counters.reordered / N - pi) < SIGMAS * stderr


def test_held_message_waits_for_the_next_message_that_is_not_lost():
    # reorder = 1 holds every other message; the window makes message 1 (t = 1) lost
    link = channel([{"reorder": 1.0}, {"loss": 1.0, "window": [1, 2]}])
    link.submit(0.0, b"0")
    assert link.pop_due(0.0) == () and link.pending == 1 and link.next_due == math.inf
    link.submit(1.0, b"1")
    assert link.pop_due(1.0) == () and link.pending == 1
    link.submit(2.0, b"2")
    assert link.pop_due(2.0) == [b"2", b"0"]
    assert link.counters.dropped == 1 and link.counters.reordered == 1


# ---------------------------------------------------------------------------
# Windows, partitions, combination


def test_window_switches_faults_on_and_off():
    link = channel([{"loss": 1.0, "window": [5, 15]}])
    for k in range(40):
        t = k * 0.5
        link.submit(t, b"m")
        assert (link.pop_due(t) == ()) == (5 <= t < 15), t


def test_partition_by_agents_cuts_every_link_of_the_agent():
    plan = FaultPlan.from_config([{"agents": [3], "loss": 1.0, "window": [5, 15]}], seed=1)
    cut = [plan.link(3, 1), plan.link(1, 3), plan.link(0, 3), plan.link(3, 2)]
    kept = [plan.link(1, 2), plan.link(2, 1), plan.link(0, 1)]
    assert all(not link.passthrough for link in cut) and all(link.passthrough for link in kept)
    for k in range(200):
        t = k * 0.1
        for link in cut + kept:
            link.submit(t, b"m")
            got = link.pop_due(t)
            assert (got == ()) == (link in cut and 5 <= t < 15)
    counters = plan.counters()
    assert counters["3->1"]["dropped"] == 100 and counters["1->2"]["dropped"] == 0


def test_links_list_and_star():
    plan = FaultPlan.from_config([{"links": [[1, 2], [0, 2]], "latency_ms": 3}])
    assert not plan.link(1, 2).passthrough and not plan.link(0, 2).passthrough
    assert plan.link(2, 1).passthrough
    star = FaultPlan.from_config([{"links": "*", "latency_ms": 3}])
    assert not star.link(2, 1).passthrough and not star.link(0, 5).passthrough
    nothing = FaultPlan.from_config([{"agents": [], "latency_ms": 3}])
    assert nothing.link(1, 2).passthrough


def test_tables_compose_latency_adds_and_losses_multiply():
    delays = delays_of([{"latency_ms": 2}, {"links": [[1, 2]], "latency_ms": 3}], n=10)
    assert all(d == pytest.approx(0.005, abs=1e-15) for d in delays)
    lost = losses_of([{"loss": 0.5}, {"loss": 0.5}])
    assert abs(sum(lost) / N - 0.75) < SIGMAS * math.sqrt(0.75 * 0.25 / N)


def test_no_tables_is_pass_through():
    plan = FaultPlan.from_config(None, seed=3)
    assert not plan
    link = plan.link(1, 2)
    assert link.passthrough
    link.submit(2.0, b"a")
    link.submit(2.0, b"b")
    assert link.next_due == 2.0
    assert link.pop_due(1.9) == ()
    assert link.pop_due(2.0) == [b"a", b"b"]
    assert plan.link(1, 2) is link
    assert plan.counters()["1->2"]["delivered"] == 2


def test_non_finite_time_is_rejected_and_counted_not_raised():
    for tables in ([], [{"latency_ms": 1, "loss": 0.5}]):
        link = channel(tables)
        for bad in (math.nan, math.inf, -math.inf):
            link.submit(bad, b"x")
        assert link.counters.rejected == 3 and link.counters.submitted == 0
        assert link.pending == 0 and link.next_due == math.inf


def test_counters_are_json_serialisable():
    plan = FaultPlan.from_config([{"latency_ms": 1, "jitter_ms": 1, "loss": 0.2}], seed=1)
    for link in (plan.link(2, 1), plan.link(1, 2)):
        trace(link, 100)
    data = json.loads(json.dumps(plan.counters()))
    assert list(data) == ["1->2", "2->1"]
    row = data["1->2"]
    assert row["submitted"] == 100 and row["delivered"] + row["dropped"] <= 100
    assert 0.001 <= row["mean_delay_s"] <= row["max_delay_s"] <= 0.002


# ---------------------------------------------------------------------------
# Determinism

MIXED = [
    {"latency_ms": 2, "jitter_ms": 3, "jitter": "normal", "loss": 0.1},
    {"loss_model": "gilbert_elliott", "loss": 0.05, "burst_len": 3, "duplicate": 0.05},
    {"links": [[1, 2]], "reorder": 0.1, "window": [0.5, 1.5]},
]


def test_same_seed_same_decisions():
    a = trace(FaultPlan.from_config(MIXED, seed=42).link(1, 2))
    b = trace(FaultPlan.from_config(MIXED, seed=42).link(1, 2))
    assert a == b
    assert sum(len(got) for _, got in a) < 2000  # something was lost (the test can fail)


def test_decisions_do_not_depend_on_other_links_or_creation_order():
    alone = trace(FaultPlan.from_config(MIXED, seed=42).link(1, 2))
    crowded = FaultPlan.from_config(MIXED, seed=42)
    for s, r in [(3, 1), (2, 1), (0, 2), (5, 4)]:
        trace(crowded.link(s, r), 500)
    assert trace(crowded.link(1, 2)) == alone


def test_different_seeds_and_links_differ():
    base = trace(FaultPlan.from_config(MIXED, seed=42).link(1, 2))
    assert trace(FaultPlan.from_config(MIXED, seed=43).link(1, 2)) != base
    # same tables on both directions ("*"), so only the link's own streams can tell them apart
    symmetric = FaultPlan.from_config(MIXED[:2], seed=42)
    assert trace(symmetric.link(1, 2)) != trace(symmetric.link(2, 1))


def test_changing_the_loss_rate_keeps_the_delays_of_delivered_messages():
    def delay_by_message(loss: float) -> dict[int, float]:
        link = channel([{"latency_ms": 1, "jitter_ms": 4, "loss": loss}], seed=5)
        out = {}
        for k in range(2000):
            link.submit(0.0, b"%d" % k)
            if link.pending:
                out[k] = link.next_due
                link.pop_due(link.next_due)
        return out

    clean, lossy = delay_by_message(0.0), delay_by_message(0.3)
    assert 0 < len(lossy) < len(clean)
    assert all(lossy[k] == clean[k] for k in lossy)


# ---------------------------------------------------------------------------
# Invariants over random configurations and schedules

tables_strategy = st.lists(
    st.fixed_dictionaries(
        {},
        optional={
            "latency_ms": st.floats(0, 20),
            "jitter_ms": st.floats(0, 20),
            "jitter": st.sampled_from(["uniform", "normal", "pareto"]),
            "loss": st.floats(0, 1),
            "duplicate": st.floats(0, 1),
            "reorder": st.floats(0, 1),
            "window": st.tuples(st.floats(0, 1), st.floats(1.01, 3)).map(list),
        },
    ),
    max_size=3,
)


@settings(max_examples=60, deadline=None)
@given(
    tables=tables_strategy,
    seed=st.integers(0, 2**63),
    steps=st.lists(st.tuples(st.floats(0, 0.05), st.booleans()), min_size=1, max_size=60),
)
def test_channel_invariants(tables, seed, steps):
    specs = [FaultSpec.from_table(t, i) for i, t in enumerate(tables)]
    link = FaultPlan(specs, seed).link(1, 2)
    submitted_at: dict[bytes, float] = {}
    seen: dict[bytes, int] = {}
    now = 0.0
    for k, (advance, send) in enumerate(steps):
        now += advance
        if send:
            payload = b"%d" % k
            submitted_at[payload] = now
            link.submit(now, payload)
        for payload in link.pop_due(now):
            seen[payload] = seen.get(payload, 0) + 1
            assert seen[payload] <= 2
            t = submitted_at[payload]
            latency = sum(s.latency_s for s in specs if s.is_active(t))
            assert now >= t + latency - 1e-12
        assert link.next_due > now
    c = link.counters
    assert c.delivered + c.dropped + link.pending == c.submitted + c.duplicated
    assert c.submitted == len(submitted_at)


@settings(max_examples=200, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(
            [
                "links",
                "agents",
                "window",
                "latency_ms",
                "jitter_ms",
                "jitter",
                "pareto_shape",
                "loss",
                "loss_model",
                "burst_len",
                "p",
                "r",
                "loss_good",
                "loss_bad",
                "duplicate",
                "reorder",
                "bogus",
            ]
        ),
        st.one_of(
            st.none(),
            st.booleans(),
            st.integers(-3, 5),
            st.floats(allow_nan=True),
            st.text(max_size=3),
            st.sampled_from(["*", "gilbert_elliott", "normal"]),
            st.lists(st.one_of(st.integers(-1, 4), st.floats(-1, 20)), max_size=3),
            st.lists(st.lists(st.integers(-1, 4), max_size=3), max_size=3),
        ),
    )
)
def test_any_table_is_accepted_or_rejected_with_value_error(table):
    try:
        spec = FaultSpec.from_table(table, 0)
    except ValueError as err:
        assert str(err).startswith("faults[0]")
    else:
        assert 0.0 <= spec.loss <= 1.0 and spec.latency_s >= 0.0 and spec.jitter_s >= 0.0


# ---------------------------------------------------------------------------
# Validation messages


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"loss": 1.5}, "faults[0].loss must be in [0, 1], got 1.5"),
        ({"loss": -0.1}, "faults[0].loss must be in [0, 1], got -0.1"),
        ({"loss": True}, "faults[0].loss must be a number"),
        ({"loss": math.nan}, "faults[0].loss must be a number"),
        ({"latency_ms": -1}, "faults[0].latency_ms must be a finite number >= 0, got -1.0"),
        ({"latency_ms": math.inf}, "faults[0].latency_ms must be a finite number >= 0"),
        ({"latency_ms": "5ms"}, "faults[0].latency_ms must be a number, got '5ms'"),
        ({"duplicate": 2}, "faults[0].duplicate must be in [0, 1]"),
        ({"reorder": -1}, "faults[0].reorder must be in [0, 1]"),
        ({"jitter": "gaussian"}, "faults[0].jitter must be one of uniform, normal, pareto"),
        ({"loss_model": "ge"}, "faults[0].loss_model must be one of bernoulli, gilbert_elliott"),
        ({"lost": 0.1}, "faults[0] has unknown key(s) lost"),
        ({"links": [[1, 1]]}, "faults[0].links[0] must join two different nodes"),
        ({"links": [[1]]}, "faults[0].links[0] must be a [sender, receiver] pair"),
        ({"links": [[1, -2]]}, "faults[0].links[0] must be a [sender, receiver] pair"),
        ({"links": "all"}, 'faults[0].links must be "*" or a list'),
        ({"agents": [-1]}, "faults[0].agents must be a list of node ids >= 0"),
        ({"agents": 3}, "faults[0].agents must be a list of node ids >= 0"),
        ({"window": [15, 5]}, "faults[0].window must have t0 < t1"),
        ({"window": [5]}, "faults[0].window must be [t0, t1]"),
        ({"burst_len": 3}, "faults[0].burst_len is only used with loss_model"),
        ({"pareto_shape": 3}, "faults[0].pareto_shape is only used with jitter"),
        (
            {"jitter": "pareto", "pareto_shape": 1},
            "faults[0].pareto_shape must be a finite number > 1",
        ),
        (
            {"loss_model": "gilbert_elliott", "loss": 0.6, "burst_len": 1},
            "faults[0].loss must be <= burst_len/(burst_len + 1) = 0.5",
        ),
        (
            {"loss_model": "gilbert_elliott", "loss": 0.1, "burst_len": 2, "p": 0.1, "r": 0.5},
            "not both",
        ),
        ({"loss_model": "gilbert_elliott", "loss": 0.1}, "faults[0].burst_len is required"),
        ({"loss_model": "gilbert_elliott", "loss": 1.0, "burst_len": 3}, "must be < 1"),
        ({"loss_model": "gilbert_elliott", "burst_len": 0.5, "loss": 0.1}, "burst_len must be"),
        ({"loss_model": "gilbert_elliott", "p": 0.1}, "faults[0].r is required"),
        ({"loss_model": "gilbert_elliott", "p": 0.1, "r": 0}, "faults[0].r must be in (0, 1]"),
        ({"loss_model": "gilbert_elliott"}, "needs loss and burst_len, or p and r"),
        (
            {"loss_model": "gilbert_elliott", "loss": 0.1, "burst_len": 2, "loss_bad": 0.5},
            "faults[0].loss_bad is only used with explicit p and r",
        ),
    ],
)
def test_validation_errors_name_the_key_and_the_rule(table, message):
    with pytest.raises(ValueError) as err:
        FaultSpec.from_table(table, 0)
    assert message in str(err.value)


def test_from_config_names_the_table_index_and_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"faults\[1\]\.loss"):
        FaultPlan.from_config([{"loss": 0.1}, {"loss": 2}])
    with pytest.raises(ValueError, match=r"faults\[0\] must be a table"):
        FaultPlan.from_config(["loss"])
    with pytest.raises(ValueError, match="must be a list of tables"):
        FaultPlan.from_config({"loss": 0.1})
    with pytest.raises(ValueError, match="seed must be an integer"):
        FaultPlan.from_config([], seed="1")
    with pytest.raises(ValueError, match="link ids"):
        FaultPlan.from_config([]).link(-1, 2)


# ---------------------------------------------------------------------------
# CLI shorthand


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("5ms", 0.005),
        ("0.5ms", 0.0005),
        ("2s", 2.0),
        ("500us", 0.0005),
        ("500µs", 0.0005),
        ("250ns", 2.5e-7),
        ("5", 0.005),
        (" 5 ms ", 0.005),
        ("1e3us", 0.001),
        (".5s", 0.5),
        ("0", 0.0),
        (7, 0.007),
    ],
)
def test_parse_duration(text, seconds):
    assert parse_duration(text) == pytest.approx(seconds, rel=1e-12)


@pytest.mark.parametrize(
    "text", ["", "abc", "-5ms", "5 parsecs", "5m", "inf", "nan", "5msms", None]
)
def test_parse_duration_rejects_bad_input_naming_the_flag(text):
    with pytest.raises(ValueError) as err:
        parse_duration(text, "--latency")
    assert str(err.value).startswith("--latency") and repr(text) in str(err.value)


@given(st.floats(0, 1e6), st.sampled_from([("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("", 1e-3)]))
def test_parse_duration_round_trips(value, unit):
    suffix, scale = unit
    assert parse_duration(f"{value!r}{suffix}") == pytest.approx(value * scale, rel=1e-12)


@pytest.mark.parametrize(
    ("text", "fraction"),
    [("10%", 0.1), ("0.1", 0.1), ("100%", 1.0), ("0", 0.0), ("2.5 %", 0.025), (0.3, 0.3)],
)
def test_parse_fraction(text, fraction):
    assert parse_fraction(text) == pytest.approx(fraction)


@pytest.mark.parametrize("text", ["150%", "1.5", "-1%", "ten", "", "%", None, -0.1])
def test_parse_fraction_rejects_bad_input_naming_the_flag(text):
    with pytest.raises(ValueError) as err:
        parse_fraction(text, "--loss")
    assert str(err.value).startswith("--loss") and repr(text) in str(err.value)


def test_cli_faults_makes_the_equivalent_all_links_table():
    tables = cli_faults("5ms", "1ms", "10%")
    assert tables == [
        {"links": "*", "latency_ms": 5.0, "jitter_ms": 1.0, "jitter": "uniform", "loss": 0.1}
    ]
    explicit = [{"latency_ms": 5, "jitter_ms": 1, "loss": 0.1}]
    a = trace(FaultPlan.from_config(tables, seed=1).link(3, 4))
    b = trace(FaultPlan.from_config(explicit, seed=1).link(3, 4))
    assert a == b
    assert cli_faults(duplicate="1%", reorder="0.5", jitter="2", jitter_model="pareto")[0] == {
        "links": "*",
        "jitter_ms": 2.0,
        "jitter": "pareto",
        "duplicate": 0.01,
        "reorder": 0.5,
    }


def test_cli_faults_without_effect_is_empty_and_bad_flags_are_named():
    assert cli_faults() == []
    assert cli_faults(latency="0ms", loss="0%") == []
    with pytest.raises(ValueError, match="--loss"):
        cli_faults(loss="110%")
    with pytest.raises(ValueError, match="--jitter"):
        cli_faults(jitter="fast")


def test_plant_tables_touch_only_the_plant_links_and_the_bus_tables_never_do():
    from bus.faults import PLANT_ID, cli_plant_faults

    tables = cli_faults("5ms", None, "10%") + cli_plant_faults(meas_loss="4%", cmd_latency="1ms")
    plan = FaultPlan.from_config(tables, 1)
    assert plan.link(1, 2).passthrough is False  # the bus table
    meas, cmd = plan.plant_link(PLANT_ID, 3), plan.plant_link(3, PLANT_ID)
    assert not meas.passthrough and not cmd.passthrough
    only_bus = FaultPlan.from_config(cli_faults("5ms", None, "10%"), 1)
    assert only_bus.plant_link(PLANT_ID, 3).passthrough  # "*" is the bus only
    assert "plant->3" not in only_bus.counters()
    assert {"plant->3", "3->plant", "1->2"} <= set(plan.counters())
    narrowed = FaultPlan.from_config([{"plant": "meas", "agents": [2], "loss": 1.0}])
    assert narrowed.plant_link(PLANT_ID, 3).passthrough
    assert not narrowed.plant_link(PLANT_ID, 2).passthrough
    assert narrowed.plant_link(2, PLANT_ID).passthrough  # meas only, not cmd
    with pytest.raises(ValueError, match="plant must be one of"):
        FaultPlan.from_config([{"plant": "up", "loss": 0.1}])
    with pytest.raises(ValueError, match="links is not used with plant"):
        FaultPlan.from_config([{"plant": "meas", "links": "*", "loss": 0.1}])
    with pytest.raises(ValueError, match="plant at one end"):
        plan.plant_link(1, 2)
