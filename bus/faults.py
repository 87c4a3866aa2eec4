"""Link fault injection: latency, jitter, loss, duplication, reordering, partitions.

Where faults apply
------------------
Faults act on the RECEIVING side of every directed link ``sender -> receiver``
(ints: agent ids >= 1, the leader is node 0, so the leader's reference into
agent i is the link ``0 -> i``). The receiver hands each arriving message to
``FaultPlan.link(sender, receiver).submit(now, payload)`` and takes what is due
with ``pop_due(now)``. ``now`` is swarm time in seconds (simulated time in a
simulation); nothing here reads a clock, so a run is reproducible.

Configuration
-------------
A scenario's ``[[faults]]`` tables (TOML -> list of dicts), each with:

``links``
    ``"*"`` (every link) or a list of ``[sender, receiver]`` pairs.
``agents``
    a list of node ids: every link into or out of these nodes (``0`` = the
    leader's links). A table matches a link if it is in ``links`` OR touches
    one of ``agents``; with neither key the table matches every link.
``window``
    ``[t0, t1]``: the table is active for messages submitted at
    ``t0 <= now < t1`` (``t1`` may be ``inf``). Default: always active.
``latency_ms`` (default 0), ``jitter_ms`` (default 0), ``jitter``
    The injected delay of a message is ``latency + J`` with ``J >= 0``, so the
    latency is the minimum delay and jitter only adds. ``jitter`` selects J,
    with ``j = jitter_ms``:

    * ``"uniform"`` (default): J ~ U[0, j]; mean j/2, sd j/sqrt(12).
    * ``"normal"``: half-normal, J = |Z| with Z ~ N(0, j^2), i.e. a normal
      with sd ``j`` truncated to non-negative extra delay; mean
      j*sqrt(2/pi) ~= 0.798 j, sd j*sqrt(1 - 2/pi) ~= 0.603 j.
    * ``"pareto"``: Lomax (Pareto I shifted to start at 0),
      J = s*((1 - U)^(-1/a) - 1), shape ``a = pareto_shape`` (default 3,
      must be > 1) and scale s = j*(a - 1), so the MEAN of J is ``j``;
      P(J > x) = (1 + x/s)^-a. With a = 3 the sd is sqrt(3) j.
``loss`` (0..1, default 0), ``loss_model``
    * ``"bernoulli"`` (default): each message is lost independently with
      probability ``loss``.
    * ``"gilbert_elliott"``: a two-state (Good/Bad) Markov chain per table and
      link, advanced once per message the table sees. A message is lost with
      probability ``loss_good`` in Good and ``loss_bad`` in Bad; then the
      state moves Good->Bad with probability ``p`` and Bad->Good with ``r``.
      The first message draws its state from the stationary distribution
      P(Bad) = p/(p + r). Stationary loss rate:
      (r*loss_good + p*loss_bad)/(p + r). Give either

      - ``loss`` and ``burst_len`` (the simple Gilbert model:
        loss_good = 0, loss_bad = 1, r = 1/burst_len, p = loss*r/(1 - loss));
        ``loss`` is then the stationary loss rate and ``burst_len`` (>= 1) the
        mean number of consecutive losses (geometric); p <= 1 requires
        loss <= burst_len/(burst_len + 1); or
      - ``p`` (0..1) and ``r`` (0 < r <= 1), with optional ``loss_good``
        (default 0) and ``loss_bad`` (default 1).

    A partition is ``loss = 1.0`` with a ``window``, e.g.
    ``agents = [3], loss = 1.0, window = [5, 15]`` cuts agent 3 off (both
    directions, and from the leader) for 5 <= t < 15.
``plant`` (``"meas"``, ``"cmd"`` or ``"both"``)
    The table applies to the links between the plant and the agents instead of the
    bus's: ``"meas"`` the plant's measurement of each agent (link ``plant -> i``),
    ``"cmd"`` each agent's command to the plant (``i -> plant``), ``"both"`` both.
    ``agents`` narrows it to those agents (``links`` is not used with ``plant``).
    Without ``plant`` a table never touches these links, so ``links = "*"`` (and the
    ``--latency/--jitter/--loss`` flags) keep meaning the bus. A lost measurement is
    one the agent does not have when it senses (it predicts its state, then holds:
    ``bus.agent_node``); a lost or late command leaves the plant on the last one
    (then the vehicle failsafe, ``sitl.failsafe``). The flags ``--meas-latency``,
    ``--meas-loss``, ``--cmd-latency`` and ``--cmd-loss`` build such tables.
``duplicate`` (0..1, default 0)
    With this probability a delivered message is delivered twice; the copy
    gets the same latency and its own, independently drawn jitter (so it may
    arrive before the original). At most one copy per message.
``reorder`` (0..1, default 0)
    With this probability a message is held back behind the next one: it is
    not scheduled until the next message on the link that is not lost has
    been scheduled, and is then delivered at max(its own due time, that
    message's due time), right after it. A message that releases a held one
    is never held itself, so in the long run r/(1 + r) of the messages are
    held. A held message waits (it is not in ``next_due``) until another
    message arrives; the copy of a duplicated message is never held.
    Jitter larger than the message interval also reorders, as on a real
    network; ``counters.out_of_order`` counts every delivery that comes after
    a message submitted later, whatever the cause.

Several tables on one link
--------------------------
Only the tables active at the submit time apply, and they compose like links
in series: latencies and jitter draws add; a message is lost if any table
loses it (independent draws, so survival probabilities multiply); it is
duplicated (once) if any table duplicates it, and held if any table holds it.
Every Gilbert-Elliott chain keeps its own state and does not move while its
table is inactive.

Determinism
-----------
Each link has its own random streams, seeded from a stable hash (BLAKE2b) of
``(seed, sender, receiver, purpose)`` with one stream each for loss, delay,
duplication and reordering. The same seed gives the same decisions on a link
however many other links exist and in whatever order they were created, and
changing one kind of fault (say the loss rate in a sweep) does not change the
draws of the others. Only ``random.Random.random()`` is used, whose sequence
for an integer seed is stable across Python versions.

CLI shorthand
-------------
``parse_duration("5ms") -> 0.005`` takes ``ns``, ``us``/``µs``, ``ms``, ``s``
suffixes; a plain number is milliseconds (like ``latency_ms``).
``parse_fraction("10%") -> 0.1`` also takes ``"0.1"``.
``cli_faults(latency, jitter, loss, ...)`` builds the equivalent all-links
table for ``--latency 5ms --jitter 1ms --loss 10%``.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import random
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "FaultSpec",
    "FaultPlan",
    "LinkChannel",
    "LinkCounters",
    "parse_duration",
    "parse_fraction",
    "cli_faults",
    "cli_plant_faults",
    "PLANT_ID",
]

_INF = math.inf
_JITTER_MODELS = ("uniform", "normal", "pareto")
_LOSS_MODELS = ("bernoulli", "gilbert_elliott")
_KNOWN_KEYS = frozenset(
    {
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
        "plant",
    }
)
PLANT_ID = -1  # the plant's end of a plant link: ``plant -> i`` (meas), ``i -> plant`` (cmd)
PLANT_LINKS = ("meas", "cmd", "both")
_DEFAULT_PARETO_SHAPE = 3.0


# ---------------------------------------------------------------------------
# Validated configuration


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_node_id(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_link_end(value: object) -> bool:
    return _is_node_id(value) or value == PLANT_ID


def _end_name(node: int) -> str:
    return "plant" if node == PLANT_ID else str(node)


@dataclass(frozen=True)
class FaultSpec:
    """One validated ``[[faults]]`` table, in SI units (seconds)."""

    links: frozenset[tuple[int, int]] | None = None  # None: every link
    agents: frozenset[int] = frozenset()
    window: tuple[float, float] = (-_INF, _INF)
    latency_s: float = 0.0
    jitter_s: float = 0.0
    jitter: str = "uniform"
    pareto_shape: float = _DEFAULT_PARETO_SHAPE
    loss_model: str = "bernoulli"
    loss: float = 0.0  # stationary loss rate for either model
    ge_p: float = 0.0  # Gilbert-Elliott Good->Bad
    ge_r: float = 1.0  # Gilbert-Elliott Bad->Good
    loss_good: float = 0.0
    loss_bad: float = 1.0
    duplicate: float = 0.0
    reorder: float = 0.0
    plant: str | None = None  # None: the bus's links; else which plant links (PLANT_LINKS)

    @classmethod
    def from_table(cls, table: Mapping[str, Any], index: int = 0) -> FaultSpec:
        """Validate one table; errors name it as ``faults[index].<key>``."""
        where = f"faults[{index}]"
        if not isinstance(table, Mapping):
            raise ValueError(f"{where} must be a table (dict), got {type(table).__name__}")
        unknown = sorted(str(k) for k in table if k not in _KNOWN_KEYS)
        if unknown:
            raise ValueError(
                f"{where} has unknown key(s) {', '.join(unknown)}; "
                f"known keys: {', '.join(sorted(_KNOWN_KEYS))}"
            )

        def number(key: str, default: float, lo: float, hi: float, lo_open: bool = False) -> float:
            value = table.get(key, default)
            if not _is_number(value) or math.isnan(value):
                raise ValueError(f"{where}.{key} must be a number, got {value!r}")
            value = float(value)
            if value < lo or (lo_open and value == lo) or value > hi or math.isinf(value):
                if math.isinf(hi):
                    rule = f"a finite number {'>' if lo_open else '>='} {lo:g}"
                else:
                    rule = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
                raise ValueError(f"{where}.{key} must be {rule}, got {value!r}")
            return value

        def choice(key: str, default: str, options: Sequence[str]) -> str:
            value = table.get(key, default)
            if value not in options:
                raise ValueError(
                    f"{where}.{key} must be one of {', '.join(options)}, got {value!r}"
                )
            return value

        links = cls._parse_links(table, where)
        agents = cls._parse_agents(table, where)
        plant = table.get("plant")
        if plant is not None:
            if plant not in PLANT_LINKS:
                raise ValueError(
                    f"{where}.plant must be one of {', '.join(PLANT_LINKS)}, got {plant!r}"
                )
            if "links" in table:
                raise ValueError(f"{where}.links is not used with plant (give agents instead)")
        if links is None and not agents and "links" not in table and "agents" in table:
            links = frozenset()  # `agents = []` alone matches nothing, not everything
        window = cls._parse_window(table, where)

        latency_s = number("latency_ms", 0.0, 0.0, _INF) / 1e3
        jitter_s = number("jitter_ms", 0.0, 0.0, _INF) / 1e3
        jitter = choice("jitter", "uniform", _JITTER_MODELS)
        pareto_shape = number("pareto_shape", _DEFAULT_PARETO_SHAPE, 1.0, _INF, lo_open=True)
        if "pareto_shape" in table and jitter != "pareto":
            raise ValueError(f'{where}.pareto_shape is only used with jitter = "pareto"')

        loss_model = choice("loss_model", "bernoulli", _LOSS_MODELS)
        duplicate = number("duplicate", 0.0, 0.0, 1.0)
        reorder = number("reorder", 0.0, 0.0, 1.0)
        ge_keys = [k for k in ("burst_len", "p", "r", "loss_good", "loss_bad") if k in table]
        if loss_model == "bernoulli":
            if ge_keys:
                raise ValueError(
                    f"{where}.{ge_keys[0]} is only used with loss_model = "
                    f'"gilbert_elliott" (loss_model is "bernoulli")'
                )
            loss = number("loss", 0.0, 0.0, 1.0)
            ge_p, ge_r, loss_good, loss_bad = 0.0, 1.0, loss, loss
        else:
            loss, ge_p, ge_r, loss_good, loss_bad = cls._parse_gilbert_elliott(table, where, number)

        return cls(
            links=links,
            agents=agents,
            window=window,
            latency_s=latency_s,
            jitter_s=jitter_s,
            jitter=jitter,
            pareto_shape=pareto_shape,
            loss_model=loss_model,
            loss=loss,
            ge_p=ge_p,
            ge_r=ge_r,
            loss_good=loss_good,
            loss_bad=loss_bad,
            duplicate=duplicate,
            reorder=reorder,
            plant=plant,
        )

    @staticmethod
    def _parse_links(table: Mapping[str, Any], where: str) -> frozenset[tuple[int, int]] | None:
        if "links" not in table:
            return None
        value = table["links"]
        if value == "*":
            return None
        if isinstance(value, str) or not isinstance(value, Sequence):
            raise ValueError(
                f'{where}.links must be "*" or a list of [sender, receiver] pairs, got {value!r}'
            )
        pairs = set()
        for k, pair in enumerate(value):
            if (
                isinstance(pair, str)
                or not isinstance(pair, Sequence)
                or len(pair) != 2
                or not all(_is_node_id(node) for node in pair)
            ):
                raise ValueError(
                    f"{where}.links[{k}] must be a [sender, receiver] pair of node ids >= 0, "
                    f"got {pair!r}"
                )
            if pair[0] == pair[1]:
                raise ValueError(f"{where}.links[{k}] must join two different nodes, got {pair!r}")
            pairs.add((int(pair[0]), int(pair[1])))
        return frozenset(pairs)

    @staticmethod
    def _parse_agents(table: Mapping[str, Any], where: str) -> frozenset[int]:
        value = table.get("agents", [])
        if (
            isinstance(value, str)
            or not isinstance(value, Sequence)
            or not all(_is_node_id(node) for node in value)
        ):
            raise ValueError(f"{where}.agents must be a list of node ids >= 0, got {value!r}")
        return frozenset(int(node) for node in value)

    @staticmethod
    def _parse_window(table: Mapping[str, Any], where: str) -> tuple[float, float]:
        if "window" not in table:
            return (-_INF, _INF)
        value = table["window"]
        if (
            isinstance(value, str)
            or not isinstance(value, Sequence)
            or len(value) != 2
            or not all(_is_number(t) and not math.isnan(t) for t in value)
        ):
            raise ValueError(f"{where}.window must be [t0, t1] in seconds, got {value!r}")
        t0, t1 = float(value[0]), float(value[1])
        if not t0 < t1:
            raise ValueError(f"{where}.window must have t0 < t1, got {value!r}")
        return (t0, t1)

    @staticmethod
    def _parse_gilbert_elliott(
        table: Mapping[str, Any], where: str, number: Any
    ) -> tuple[float, float, float, float, float]:
        """Returns (stationary loss, p, r, loss_good, loss_bad)."""
        by_burst = "burst_len" in table or "loss" in table
        by_chain = "p" in table or "r" in table
        if by_burst and by_chain:
            raise ValueError(
                f"{where}: give either loss and burst_len, or p and r (with optional "
                f"loss_good, loss_bad) for the gilbert_elliott loss model, not both"
            )
        if by_burst:
            if "burst_len" not in table or "loss" not in table:
                missing = "burst_len" if "burst_len" not in table else "loss"
                raise ValueError(f"{where}.{missing} is required for the gilbert_elliott model")
            for key in ("loss_good", "loss_bad"):
                if key in table:
                    raise ValueError(
                        f"{where}.{key} is only used with explicit p and r "
                        "(loss and burst_len fix loss_good = 0, loss_bad = 1)"
                    )
            loss = number("loss", 0.0, 0.0, 1.0)
            burst_len = number("burst_len", 1.0, 1.0, _INF)
            if loss >= 1.0:
                raise ValueError(
                    f"{where}.loss must be < 1 with the gilbert_elliott model, got {loss!r} "
                    "(a permanent outage is loss = 1.0 with the bernoulli model)"
                )
            ge_r = 1.0 / burst_len
            ge_p = loss * ge_r / (1.0 - loss)
            if ge_p > 1.0 + 1e-12:
                raise ValueError(
                    f"{where}.loss must be <= burst_len/(burst_len + 1) = "
                    f"{burst_len / (burst_len + 1.0):g} for burst_len = {burst_len:g}, "
                    f"got {loss!r}"
                )
            return loss, min(ge_p, 1.0), ge_r, 0.0, 1.0
        if not by_chain:
            raise ValueError(
                f'{where} with loss_model = "gilbert_elliott" needs loss and burst_len, or p and r'
            )
        if "p" not in table or "r" not in table:
            missing = "p" if "p" not in table else "r"
            raise ValueError(f"{where}.{missing} is required with the other of p, r")
        ge_p = number("p", 0.0, 0.0, 1.0)
        ge_r = number("r", 1.0, 0.0, 1.0, lo_open=True)
        loss_good = number("loss_good", 0.0, 0.0, 1.0)
        loss_bad = number("loss_bad", 1.0, 0.0, 1.0)
        loss = (ge_r * loss_good + ge_p * loss_bad) / (ge_p + ge_r)
        return loss, ge_p, ge_r, loss_good, loss_bad

    def matches(self, sender: int, receiver: int) -> bool:
        """True if this table applies to the directed link sender -> receiver."""
        if sender == PLANT_ID or receiver == PLANT_ID:
            if self.plant is None:
                return False
            meas = sender == PLANT_ID
            if self.plant != "both" and self.plant != ("meas" if meas else "cmd"):
                return False
            return not self.agents or (receiver if meas else sender) in self.agents
        if self.plant is not None:
            return False
        if self.links is None and not self.agents:
            return True
        if self.links is not None and (sender, receiver) in self.links:
            return True
        return sender in self.agents or receiver in self.agents

    def is_active(self, now: float) -> bool:
        return self.window[0] <= now < self.window[1]

    @property
    def jitter_mean_s(self) -> float:
        """Mean of the jitter J (seconds), for reports and tests."""
        if self.jitter == "uniform":
            return self.jitter_s / 2.0
        if self.jitter == "normal":
            return self.jitter_s * math.sqrt(2.0 / math.pi)
        return self.jitter_s


# ---------------------------------------------------------------------------
# Per-link state


def _stream(seed: int, sender: int, receiver: int, purpose: str) -> random.Random:
    """A random stream that depends only on (seed, link, purpose), never on Python's hash salt."""
    digest = hashlib.blake2b(
        f"swarm.faults/{seed}/{sender}/{receiver}/{purpose}".encode(), digest_size=16
    ).digest()
    return random.Random(int.from_bytes(digest, "big"))


_UNIFORM, _NORMAL, _PARETO = 0, 1, 2
_JITTER_CODE = {"uniform": _UNIFORM, "normal": _NORMAL, "pareto": _PARETO}


class _LinkFault:
    """A FaultSpec flattened into attributes for the per-message loop, plus its GE state."""

    __slots__ = (
        "t0",
        "t1",
        "latency",
        "jitter_kind",
        "jitter_scale",
        "pareto_exp",
        "gilbert",
        "loss",
        "p",
        "r",
        "loss_good",
        "loss_bad",
        "bad",
        "duplicate",
        "reorder",
    )

    def __init__(self, spec: FaultSpec) -> None:
        self.t0, self.t1 = spec.window
        self.latency = spec.latency_s
        self.jitter_kind = _JITTER_CODE[spec.jitter]
        if self.jitter_kind == _PARETO:
            self.jitter_scale = spec.jitter_s * (spec.pareto_shape - 1.0)
        else:
            self.jitter_scale = spec.jitter_s
        self.pareto_exp = -1.0 / spec.pareto_shape
        self.gilbert = spec.loss_model == "gilbert_elliott"
        self.loss = spec.loss
        self.p, self.r = spec.ge_p, spec.ge_r
        self.loss_good, self.loss_bad = spec.loss_good, spec.loss_bad
        self.bad: bool | None = None  # GE state; None until the first message
        self.duplicate = spec.duplicate
        self.reorder = spec.reorder

    def jitter_sample(self, rng: random.Random) -> float:
        u = rng.random()
        if self.jitter_kind == _UNIFORM:
            return self.jitter_scale * u
        if self.jitter_kind == _NORMAL:
            # Box-Muller from random() only, so the sequence is stable across Python versions.
            radius = math.sqrt(-2.0 * math.log(1.0 - u))
            return self.jitter_scale * abs(radius * math.cos(2.0 * math.pi * rng.random()))
        return self.jitter_scale * ((1.0 - u) ** self.pareto_exp - 1.0)

    def lost(self, rng: random.Random) -> bool:
        if not self.gilbert:
            return rng.random() < self.loss
        if self.bad is None:
            self.bad = rng.random() < self.p / (self.p + self.r)
        if self.bad:
            lost = rng.random() < self.loss_bad
            self.bad = not rng.random() < self.r
        else:
            lost = rng.random() < self.loss_good
            self.bad = rng.random() < self.p
        return lost


class LinkCounters:
    """What a link did to its messages. ``delay_*`` are over delivered copies, in seconds."""

    __slots__ = (
        "submitted",
        "delivered",
        "dropped",
        "delayed",
        "duplicated",
        "reordered",
        "out_of_order",
        "rejected",
        "delay_sum",
        "max_delay",
    )

    def __init__(self) -> None:
        self.submitted = 0  # messages handed to submit() with a valid time
        self.delivered = 0  # copies returned by pop_due (duplicates count twice)
        self.dropped = 0  # lost messages
        self.delayed = 0  # delivered copies with injected delay > 0
        self.duplicated = 0  # extra copies scheduled
        self.reordered = 0  # messages held back behind the next one
        self.out_of_order = 0  # deliveries after a later-submitted message, any cause
        self.rejected = 0  # submit() calls with a non-finite time
        self.delay_sum = 0.0
        self.max_delay = 0.0

    @property
    def mean_delay(self) -> float:
        return self.delay_sum / self.delivered if self.delivered else 0.0

    def as_dict(self) -> dict[str, int | float]:
        return {
            "submitted": self.submitted,
            "delivered": self.delivered,
            "dropped": self.dropped,
            "delayed": self.delayed,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "out_of_order": self.out_of_order,
            "rejected": self.rejected,
            "mean_delay_s": self.mean_delay,
            "max_delay_s": self.max_delay,
        }


_NOTHING_DUE: tuple[bytes, ...] = ()


class LinkChannel:
    """One directed link's delivery queue.

    With no matching table this is a pass-through: a message submitted at ``now``
    is due at ``now``. ``passthrough`` tells a transport it may skip the channel.
    """

    __slots__ = ("sender", "receiver", "counters", "_heap", "_order", "_last_index")

    passthrough = True

    def __init__(self, sender: int, receiver: int) -> None:
        self.sender = sender
        self.receiver = receiver
        self.counters = LinkCounters()
        # entries: (due, tie-break order, submit index, submit time, payload)
        self._heap: list[tuple[float, int, int, float, bytes]] = []
        self._order = 0
        self._last_index = -1  # highest submit index delivered so far

    def submit(self, now: float, payload: bytes) -> None:
        """Hand over a message that arrived at ``now``; a non-finite ``now`` is rejected."""
        counters = self.counters
        if not -_INF < now < _INF:
            counters.rejected += 1
            return
        index = counters.submitted
        counters.submitted = index + 1
        self._order += 1
        heapq.heappush(self._heap, (now, self._order, index, now, payload))

    def pop_due(self, now: float) -> Sequence[bytes]:
        """Payloads due at or before ``now``, in delivery order (an empty tuple if none)."""
        heap = self._heap
        if not heap or not heap[0][0] <= now:
            return _NOTHING_DUE
        counters = self.counters
        due_payloads = []
        while heap and heap[0][0] <= now:
            due, _, index, submitted_at, payload = heapq.heappop(heap)
            delay = due - submitted_at
            if delay > 0.0:
                counters.delayed += 1
                counters.delay_sum += delay
                if delay > counters.max_delay:
                    counters.max_delay = delay
            if index < self._last_index:
                counters.out_of_order += 1
            else:
                self._last_index = index
            due_payloads.append(payload)
        counters.delivered += len(due_payloads)
        return due_payloads

    @property
    def next_due(self) -> float:
        """Due time of the next scheduled delivery; inf if none (held messages are not)."""
        return self._heap[0][0] if self._heap else _INF

    @property
    def pending(self) -> int:
        """Messages scheduled but not yet delivered."""
        return len(self._heap)


class _FaultyLinkChannel(LinkChannel):
    """A link with at least one matching fault table."""

    __slots__ = ("_faults", "_loss_rng", "_delay_rng", "_dup_rng", "_reorder_rng", "_held")

    passthrough = False

    def __init__(self, sender: int, receiver: int, specs: Iterable[FaultSpec], seed: int) -> None:
        super().__init__(sender, receiver)
        self._faults = tuple(_LinkFault(spec) for spec in specs)
        self._loss_rng = _stream(seed, sender, receiver, "loss")
        self._delay_rng = _stream(seed, sender, receiver, "delay")
        self._dup_rng = _stream(seed, sender, receiver, "duplicate")
        self._reorder_rng = _stream(seed, sender, receiver, "reorder")
        self._held: tuple[float, int, float, bytes] | None = None  # (due, index, t, payload)

    def submit(self, now: float, payload: bytes) -> None:
        counters = self.counters
        if not -_INF < now < _INF:
            counters.rejected += 1
            return
        index = counters.submitted
        counters.submitted = index + 1

        # Every active table draws from every stream it uses, whatever the other
        # outcomes, so e.g. the delays of message k do not depend on the loss rate.
        lost = duplicated = hold = False
        delay = 0.0
        for fault in self._faults:
            if not fault.t0 <= now < fault.t1:
                continue
            if fault.loss > 0.0 and fault.lost(self._loss_rng):
                lost = True
            delay += fault.latency
            if fault.jitter_scale > 0.0:
                delay += fault.jitter_sample(self._delay_rng)
            if fault.duplicate > 0.0 and self._dup_rng.random() < fault.duplicate:
                duplicated = True
            if fault.reorder > 0.0 and self._reorder_rng.random() < fault.reorder:
                hold = True

        if lost:
            counters.dropped += 1
            return
        heap = self._heap
        due = now + delay
        self._order += 1
        if self._held is not None:
            # This message overtakes the held one, which then follows right behind it.
            heapq.heappush(heap, (due, self._order, index, now, payload))
            held_due, held_index, held_at, held_payload = self._held
            self._held = None
            self._order += 1
            heapq.heappush(
                heap, (max(held_due, due), self._order, held_index, held_at, held_payload)
            )
        elif hold:
            self._held = (due, index, now, payload)
            counters.reordered += 1
        else:
            heapq.heappush(heap, (due, self._order, index, now, payload))

        if duplicated:
            copy_delay = 0.0
            for fault in self._faults:
                if fault.t0 <= now < fault.t1:
                    copy_delay += fault.latency
                    if fault.jitter_scale > 0.0:
                        copy_delay += fault.jitter_sample(self._dup_rng)
            counters.duplicated += 1
            self._order += 1
            heapq.heappush(heap, (now + copy_delay, self._order, index, now, payload))

    @property
    def pending(self) -> int:
        """Messages scheduled but not yet delivered, plus a held one."""
        return len(self._heap) + (self._held is not None)


class FaultPlan:
    """The fault tables of a run and one channel per directed link that asked for one."""

    def __init__(self, specs: Sequence[FaultSpec] = (), seed: int = 0) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ValueError(f"fault seed must be an integer, got {seed!r}")
        self.specs = tuple(specs)
        self.seed = seed
        self._channels: dict[tuple[int, int], LinkChannel] = {}

    @classmethod
    def from_config(cls, tables: Sequence[Mapping[str, Any]] | None, seed: int = 0) -> FaultPlan:
        """Validate a scenario's ``[[faults]]`` tables (None or [] means no faults)."""
        if tables is None:
            tables = []
        if isinstance(tables, Mapping) or isinstance(tables, str | bytes):
            raise ValueError("faults must be a list of tables ([[faults]] in TOML)")
        return cls([FaultSpec.from_table(t, i) for i, t in enumerate(tables)], seed)

    def link(self, sender: int, receiver: int) -> LinkChannel:
        """The channel of sender -> receiver (created once, then the same object)."""
        if not (_is_node_id(sender) and _is_node_id(receiver)):
            raise ValueError(f"link ids must be ints >= 0, got {sender!r} -> {receiver!r}")
        return self._channel(sender, receiver)

    def _channel(self, sender: int, receiver: int) -> LinkChannel:
        key = (sender, receiver)
        channel = self._channels.get(key)
        if channel is None:
            specs = [spec for spec in self.specs if spec.matches(sender, receiver)]
            if specs:
                channel = _FaultyLinkChannel(sender, receiver, specs, self.seed)
            else:
                channel = LinkChannel(sender, receiver)
            self._channels[key] = channel
        return channel

    def plant_link(self, sender: int, receiver: int) -> LinkChannel:
        """A plant link (one end ``PLANT_ID``): its channel if a ``plant`` table matches it,
        else a pass-through that is not listed in ``counters`` (runs without plant faults
        report the links they always did)."""
        if (sender == PLANT_ID) == (receiver == PLANT_ID) or not (
            _is_link_end(sender) and _is_link_end(receiver)
        ):
            raise ValueError(
                f"a plant link has the plant at one end, got {sender!r} -> {receiver!r}"
            )
        if not any(spec.matches(sender, receiver) for spec in self.specs):
            return LinkChannel(sender, receiver)
        return self._channel(sender, receiver)

    def counters(self) -> dict[str, dict[str, int | float]]:
        """``{"<sender>-><receiver>": {...}}`` for every link used, JSON-serialisable
        (the plant's end is named ``plant``)."""
        return {
            f"{_end_name(s)}->{_end_name(r)}": self._channels[(s, r)].counters.as_dict()
            for s, r in sorted(self._channels)
        }

    def __bool__(self) -> bool:
        return bool(self.specs)


# ---------------------------------------------------------------------------
# CLI shorthand

_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ns|us|µs|ms|s)?\s*$")
_UNIT_SECONDS = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, None: 1e-3}


def parse_duration(text: str | float, flag: str = "duration") -> float:
    """``"5ms"`` -> 0.005 s. Units ns, us (µs), ms, s; a plain number is milliseconds."""
    if _is_number(text):
        value = float(text) * 1e-3
        if math.isfinite(value) and value >= 0.0:
            return value
        raise ValueError(f"{flag}: duration must be a finite number >= 0, got {text!r}")
    match = _DURATION.match(text) if isinstance(text, str) else None
    if match is None:
        raise ValueError(
            f"{flag}: cannot read {text!r} as a duration "
            "(use e.g. 5ms, 0.5ms, 2s, 500us; a plain number is milliseconds)"
        )
    value = float(match.group(1)) * _UNIT_SECONDS[match.group(2)]
    if not math.isfinite(value):
        raise ValueError(f"{flag}: duration must be finite, got {text!r}")
    return value


_FRACTION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(%?)\s*$")


def parse_fraction(text: str | float, flag: str = "fraction") -> float:
    """``"10%"`` -> 0.1, ``"0.1"`` -> 0.1; must end up in [0, 1]."""
    if _is_number(text):
        value = float(text)
    else:
        match = _FRACTION.match(text) if isinstance(text, str) else None
        if match is None:
            raise ValueError(f"{flag}: cannot read {text!r} as a fraction (use e.g. 10% or 0.1)")
        value = float(match.group(1)) / (100.0 if match.group(2) else 1.0)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{flag}: must be between 0 and 1 (0% and 100%), got {text!r}")
    return value


def cli_faults(
    latency: str | float | None = None,
    jitter: str | float | None = None,
    loss: str | float | None = None,
    *,
    duplicate: str | float | None = None,
    reorder: str | float | None = None,
    jitter_model: str = "uniform",
) -> list[dict[str, Any]]:
    """The all-links ``[[faults]]`` table equivalent to ``--latency/--jitter/--loss`` flags.

    Returns ``[]`` when no flag injects anything, so a plan built from it is
    pass-through. The table is validated before it is returned.
    """
    table: dict[str, Any] = {"links": "*"}
    if latency is not None:
        table["latency_ms"] = parse_duration(latency, "--latency") * 1e3
    if jitter is not None:
        table["jitter_ms"] = parse_duration(jitter, "--jitter") * 1e3
        table["jitter"] = jitter_model
    if loss is not None:
        table["loss"] = parse_fraction(loss, "--loss")
    if duplicate is not None:
        table["duplicate"] = parse_fraction(duplicate, "--duplicate")
    if reorder is not None:
        table["reorder"] = parse_fraction(reorder, "--reorder")
    if not any(table.get(k) for k in ("latency_ms", "jitter_ms", "loss", "duplicate", "reorder")):
        return []
    FaultSpec.from_table(table, 0)
    return [table]


def cli_plant_faults(
    meas_latency: str | float | None = None,
    meas_loss: str | float | None = None,
    cmd_latency: str | float | None = None,
    cmd_loss: str | float | None = None,
) -> list[dict[str, Any]]:
    """The ``plant`` tables of ``--meas-latency/--meas-loss/--cmd-latency/--cmd-loss``.

    A late measurement (``--meas-loss 4%``: 4 % of them miss the agent's step) and a late
    or lost command are faults of the plant's links, as latency and loss are of the bus's.
    """
    tables = []
    for plant, latency, loss, flag in (
        ("meas", meas_latency, meas_loss, "--meas"),
        ("cmd", cmd_latency, cmd_loss, "--cmd"),
    ):
        table: dict[str, Any] = {"plant": plant}
        if latency is not None:
            table["latency_ms"] = parse_duration(latency, f"{flag}-latency") * 1e3
        if loss is not None:
            table["loss"] = parse_fraction(loss, f"{flag}-loss")
        if table.get("latency_ms") or table.get("loss"):
            FaultSpec.from_table(table, len(tables))
            tables.append(table)
    return tables
