"""Typed, validated parameter sets of the controller and the observers.

Each violation raises :class:`ParameterError` naming the parameter and the rule,
so a scenario author sees *what* to fix (``controller.alpha: s^3 + 15 s^2 + 30 s
+ 40 must be Hurwitz``), not a stack trace from deep inside a step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

LAWS = ("barrier", "linear")
COMPENSATIONS = ("none", "predict", "observer", "default")
# How the continuous-time law is sampled (docs/controller.md, "Sampled-data form"):
# "paper" is forward Euler of (21), (22), (27)-(29) with tanh(a s), as printed;
# "implicit" solves the switching term and the barrier gain at the end of the step.
DISCRETISATIONS = ("implicit", "paper")


class ParameterError(ValueError):
    """A parameter breaks a rule of the paper or of the implementation."""


def _positive(name: str, value: float) -> float:
    v = _number(name, value)
    if not v > 0.0:
        raise ParameterError(f"{name} must be > 0, got {value!r}")
    return v


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return v


def _vector(name: str, value: Any, length: int) -> tuple[float, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ParameterError(f"{name} must be a list of {length} numbers, got {value!r}")
    if len(value) != length:
        raise ParameterError(f"{name} must have {length} entries, got {len(value)}")
    return tuple(_number(f"{name}[{i}]", v) for i, v in enumerate(value))


def _pair(name: str, value: Any) -> tuple[float, float]:
    """A scalar applies to both loops (1: the consensus law, 2: the disturbance observer)."""
    if isinstance(value, Sequence) and not isinstance(value, str):
        a, b = _vector(name, value, 2)
        return _positive(f"{name}[0]", a), _positive(f"{name}[1]", b)
    v = _positive(name, value)
    return v, v


def is_hurwitz(alpha: Sequence[float]) -> bool:
    """Whether s^n + alpha_n s^(n-1) + ... + alpha_2 s + alpha_1 is Hurwitz (Lemma 3)."""
    coeffs = [1.0, *reversed([float(a) for a in alpha])]
    roots = np.roots(coeffs)
    # A relative margin: np.roots puts the imaginary-axis roots of a marginal
    # polynomial, e.g. (s + 1)(s^2 + 1), at real parts of +-1e-16.
    return bool(np.all(roots.real < -1e-9 * np.maximum(1.0, np.abs(roots))))


def beta_from_beta_n(beta_n: float, n: int) -> tuple[float, ...]:
    """Exponents of Lemma 3, (11): beta_{i-1} = beta_i beta_{i+1} / (2 beta_{i+1} - beta_i)."""
    b = [0.0] * (n + 2)
    b[n + 1] = 1.0
    b[n] = beta_n
    for i in range(n, 1, -1):
        b[i - 1] = b[i] * b[i + 1] / (2.0 * b[i + 1] - b[i])
    return tuple(b[1 : n + 1])


@dataclass(frozen=True)
class ControllerParams:
    """Gains of the consensus law (19)-(25) / (43)-(48) and of the observer (26)-(29).

    Pairs are (loop 1: the sliding-mode term u_s, (21)-(22); loop 2: the
    disturbance observer, (28)-(29)). ``K`` are the adaptation rates K_bar of
    (8), ``K0`` the initial adaptive gains K_a(0) (note 10 of IMPLEMENTING.md).
    """

    n: int
    law: str = "barrier"
    alpha: tuple[float, ...] = ()
    beta: tuple[float, ...] = ()
    K: tuple[float, float] = (100.0, 100.0)
    K0: tuple[float, float] = (10.0, 10.0)
    omega: tuple[float, float] = (0.01, 0.01)
    p: tuple[float, float] = (5.0, 5.0)
    a: float = 100.0
    compensation: str = "default"
    # "paper" stays the default for now: in real time (loop overruns, late and predicted
    # measurements) the implicit form diverged in 2 of 3 runs of paper case 1 at dt = 2 ms
    # (in-process it gives 2.7e-6 there). docs/controller.md, "Sampled-data form".
    discretisation: str = "paper"

    @classmethod
    def from_mapping(cls, n: int, table: Mapping[str, Any]) -> ControllerParams:
        """Build from a scenario's ``[controller]`` table (``beta`` or ``beta_n``)."""
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ParameterError(f"model order n must be an int >= 1, got {n!r}")
        known = {
            "law",
            "alpha",
            "beta",
            "beta_n",
            "K",
            "K0",
            "omega",
            "p",
            "a",
            "compensation",
            "discretisation",
        }
        unknown = sorted(set(table) - known)
        if unknown:
            raise ParameterError(f"controller: unknown key(s) {unknown}; known: {sorted(known)}")
        if "alpha" not in table:
            raise ParameterError("controller.alpha is required (n gains, Lemma 3)")
        alpha = _vector("controller.alpha", table["alpha"], n)
        if "beta" in table and "beta_n" in table:
            raise ParameterError("controller: give either beta or beta_n, not both")
        if "beta" in table:
            beta = _vector("controller.beta", table["beta"], n)
        elif "beta_n" in table:
            beta_n = _number("controller.beta_n", table["beta_n"])
            if not 0.0 < beta_n < 1.0:
                raise ParameterError(f"controller.beta_n must be in (0, 1) (Lemma 3), got {beta_n}")
            beta = beta_from_beta_n(beta_n, n)
        else:
            raise ParameterError("controller.beta or controller.beta_n is required (Lemma 3, (11))")
        law = table.get("law", "barrier")
        comp = table.get("compensation", "default")
        return cls(
            n=n,
            law=law,
            alpha=alpha,
            beta=beta,
            K=_pair("controller.K", table.get("K", 100.0)),
            K0=_pair("controller.K0", table.get("K0", 10.0)),
            omega=_pair("controller.omega", table.get("omega", 0.01)),
            p=_pair("controller.p", table.get("p", 5.0)),
            a=_positive("controller.a", table.get("a", 100.0)),
            compensation=comp,
            discretisation=table.get("discretisation", "paper"),
        )

    def __post_init__(self) -> None:
        n = self.n
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ParameterError(f"model order n must be an int >= 1, got {n!r}")
        if self.law not in LAWS:
            raise ParameterError(f"controller.law must be one of {LAWS}, got {self.law!r}")
        if self.compensation not in COMPENSATIONS:
            raise ParameterError(
                f"controller.compensation must be one of {COMPENSATIONS}, got {self.compensation!r}"
            )
        if self.discretisation not in DISCRETISATIONS:
            raise ParameterError(
                f"controller.discretisation must be one of {DISCRETISATIONS}, "
                f"got {self.discretisation!r}"
            )
        _vector("controller.alpha", self.alpha, n)
        _vector("controller.beta", self.beta, n)
        for i, a in enumerate(self.alpha):
            _positive(f"controller.alpha[{i}]", a)
        if not is_hurwitz(self.alpha):
            poly = " + ".join(
                [f"s^{n}"]
                + [
                    f"{self.alpha[k]:g} s^{k}" if k else f"{self.alpha[0]:g}"
                    for k in range(n - 1, -1, -1)
                ]
            )
            raise ParameterError(f"controller.alpha: {poly} must be Hurwitz (Lemma 3)")
        for i, b in enumerate(self.beta):
            if not 0.0 < b <= 1.0:
                raise ParameterError(f"controller.beta[{i}] must be in (0, 1], got {b}")
        expected = beta_from_beta_n(self.beta[-1], n)
        if any(
            abs(b - e) > 1e-6 * max(1.0, abs(e)) for b, e in zip(self.beta, expected, strict=True)
        ):
            want = ", ".join(f"{e:.6g}" for e in expected)
            raise ParameterError(
                f"controller.beta must satisfy (11) with beta_n = {self.beta[-1]:g}: "
                f"expected [{want}] (or give beta_n alone)"
            )
        for name in ("K", "K0", "omega", "p"):
            for i, v in enumerate(getattr(self, name)):
                _positive(f"controller.{name}[{i}]", v)
        _positive("controller.a", self.a)

    def replace(self, **changes: Any) -> ControllerParams:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return ControllerParams(**values)


@dataclass(frozen=True)
class ObserverParams:
    """The cascaded high-gain observer (35)-(40): gains gamma_1..gamma_n, bounds M_2..M_n, eps."""

    n: int
    gamma: tuple[float, ...] = field(default=())
    M: tuple[float, ...] = field(default=())
    eps: float = 0.005

    @classmethod
    def from_mapping(cls, n: int, table: Mapping[str, Any]) -> ObserverParams:
        known = {"gamma", "M", "eps"}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ParameterError(f"observer: unknown key(s) {unknown}; known: {sorted(known)}")
        for key in ("gamma", "M", "eps"):
            if key not in table:
                raise ParameterError(f'observer.{key} is required for measurement = "output"')
        gamma = _vector("observer.gamma", table["gamma"], n)
        M = _vector("observer.M", table["M"], n - 1) if n > 1 else ()
        return cls(n=n, gamma=gamma, M=M, eps=_number("observer.eps", table["eps"]))

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ParameterError("observer: the cascaded observer needs order n >= 2")
        _vector("observer.gamma", self.gamma, self.n)
        _vector("observer.M", self.M, self.n - 1)
        for i, g in enumerate(self.gamma):
            _positive(f"observer.gamma[{i}]", g)
        for i, m in enumerate(self.M):
            _positive(f"observer.M[{i}] (M_{i + 2})", m)
        _positive("observer.eps", self.eps)
