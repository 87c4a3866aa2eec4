"""The virtual leader y0(t) with its derivatives up to order n (Assumption 4)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

KINDS = ("sine", "constant")


class LeaderReference:
    """Per axis ``amplitude * sin(omega t + phase) + offset`` and its derivatives.

    ``kind = "constant"`` is the same with amplitude 0. Scalars apply to one axis;
    lists give one value per axis (e.g. a 3-D circle: two sines a quarter turn apart).
    """

    def __init__(
        self,
        n: int,
        m: int = 1,
        kind: str = "sine",
        amplitude: float | Sequence[float] = 1.0,
        omega: float | Sequence[float] = 1.0,
        phase: float | Sequence[float] = 0.0,
        offset: float | Sequence[float] = 0.0,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"leader.kind must be one of {KINDS}, got {kind!r}")
        self.n, self.m, self.kind = n, m, kind

        def per_axis(name: str, v: Any) -> list[float]:
            vals = list(v) if isinstance(v, Sequence) and not isinstance(v, str) else [v] * m
            if len(vals) != m:
                raise ValueError(f"leader.{name} needs {m} values (one per axis), got {len(vals)}")
            for x in vals:
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                    raise ValueError(f"leader.{name} must be finite numbers, got {v!r}")
            return [float(x) for x in vals]

        self.amplitude = per_axis("amplitude", 0.0 if kind == "constant" else amplitude)
        self.omega = per_axis("omega", omega)
        self.phase = per_axis("phase", phase)
        self.offset = per_axis("offset", offset)

    @classmethod
    def from_mapping(cls, n: int, m: int, table: Mapping[str, Any]) -> LeaderReference:
        known = {"kind", "amplitude", "omega", "phase", "offset"}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"leader: unknown key(s) {unknown}; known: {sorted(known)}")
        return cls(n=n, m=m, **dict(table))

    def derivatives(self, t: float, out: list[float]) -> list[float]:
        """Write y0, y0', ..., y0^(n) per axis into ``out`` (length m*(n+1))."""
        n = self.n
        for a in range(self.m):
            base = a * (n + 1)
            amp, w, ph = self.amplitude[a], self.omega[a], self.phase[a]
            arg = w * t + ph
            s, c = math.sin(arg), math.cos(arg)
            scale = amp
            for k in range(n + 1):
                # d^k/dt^k sin(arg) cycles sin, cos, -sin, -cos.
                r = k & 3
                v = s if r == 0 else c if r == 1 else -s if r == 2 else -c
                out[base + k] = scale * v
                scale *= w
            out[base] += self.offset[a]
        return out
