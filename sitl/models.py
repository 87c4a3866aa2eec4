"""Built-in agent models. Each factory returns an object following firmware_py.model.Model.

``paper_agent(index)`` are the four third-order agents of Section 5.1 of the
paper; ``double_integrator`` is a multirotor axis (Remark 1) and a template
for user models.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class PaperAgent1:
    n = 3

    def f(self, x: Sequence[float]) -> float:
        return (x[0] + 2.0) * (x[0] + x[1])

    def g(self, x: Sequence[float]) -> float:
        return 1.0

    def d(self, x: Sequence[float], t: float) -> float:
        return 2.0 * math.sin(0.1 * math.pi * t)


class PaperAgent2:
    n = 3

    def f(self, x: Sequence[float]) -> float:
        return math.sin(x[1]) * (2.0 * x[0] + x[1])

    def g(self, x: Sequence[float]) -> float:
        return 3.0 - math.sin(x[0]) + math.cos(x[1])

    def d(self, x: Sequence[float], t: float) -> float:
        return 1.0 - 0.5 / (math.cos(0.2 * math.pi * t) + 3.0)


class PaperAgent3:
    n = 3

    def f(self, x: Sequence[float]) -> float:
        return 0.5 * x[0] * x[0] + 0.5 * x[1] + x[2]

    def g(self, x: Sequence[float]) -> float:
        return (2.0 - math.sin(x[1])) * (x[0] * x[0] + 1.0)

    def d(self, x: Sequence[float], t: float) -> float:
        return 1.0 / (1.0 + x[0] * x[0]) - math.sin(x[1]) + 0.1


class PaperAgent4:
    n = 3

    def f(self, x: Sequence[float]) -> float:
        s = x[0] + x[1] + x[2]
        return s * (0.5 * x[0] + x[1] + 2.0 * x[2])

    def g(self, x: Sequence[float]) -> float:
        return x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + 1.0

    def d(self, x: Sequence[float], t: float) -> float:
        return 1.0 / (math.sin(x[0]) + 2.0)


_PAPER = {1: PaperAgent1, 2: PaperAgent2, 3: PaperAgent3, 4: PaperAgent4}


def paper_agent(index: int) -> PaperAgent1 | PaperAgent2 | PaperAgent3 | PaperAgent4:
    """Agent ``index`` (1..4) of the paper's Section 5.1."""
    if index not in _PAPER:
        raise ValueError(f"paper_agent index must be 1, 2, 3 or 4, got {index!r}")
    return _PAPER[index]()


class DoubleIntegrator:
    """x'' = u + d per axis (Remark 1): f = 0, g = 1, a bounded sinusoidal disturbance."""

    n = 2

    def __init__(
        self, m: int = 1, amplitude: float = 0.0, frequency: float = 0.5, phase: float = 0.0
    ) -> None:
        self.m = int(m)
        self.amplitude = float(amplitude)
        self.frequency = float(frequency)
        self.phase = float(phase)

    def f(self, x: Sequence[float]) -> float:
        return 0.0

    def g(self, x: Sequence[float]) -> float:
        return 1.0

    def d(self, x: Sequence[float], t: float, axis: int = 0) -> float:
        return self.amplitude * math.sin(2.0 * math.pi * self.frequency * t + self.phase + axis)


def double_integrator(
    m: int = 1, amplitude: float = 0.0, frequency: float = 0.5, phase: float = 0.0
) -> DoubleIntegrator:
    return DoubleIntegrator(m, amplitude, frequency, phase)
