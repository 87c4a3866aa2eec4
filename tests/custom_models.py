"""User-defined models for the scenario tests: loaded as ``tests.custom_models:<factory>``.

They are not part of the project; they stand in for a user's own plant, to show a scenario
can bring any order n, any model and any disturbance without a change to the code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class Cart:
    """n = 2: x'' = -c x' + k sin(x) + (1 + 0.5 cos^2 x) u + d, a bounded d."""

    n = 2

    def __init__(self, damping: float = 0.5, stiffness: float = 0.2, phase: float = 0.0) -> None:
        self.damping, self.stiffness, self.phase = damping, stiffness, phase

    def f(self, x: Sequence[float]) -> float:
        return -self.damping * x[1] + self.stiffness * math.sin(x[0])

    def g(self, x: Sequence[float]) -> float:
        return 1.0 + 0.5 * math.cos(x[0]) ** 2

    def d(self, x: Sequence[float], t: float) -> float:
        return 0.3 * math.sin(t + self.phase) + 0.1


class Snap:
    """n = 4: x'''' = -0.1 x' + 0.05 x''' + 2 u + d, e.g. a position loop through its snap."""

    n = 4

    def __init__(self, gain: float = 2.0) -> None:
        self.gain = gain

    def f(self, x: Sequence[float]) -> float:
        return -0.1 * x[1] + 0.05 * x[3]

    def g(self, x: Sequence[float]) -> float:
        return self.gain

    def d(self, x: Sequence[float], t: float) -> float:
        return 0.2 * math.cos(0.5 * t)


def cart(damping: float = 0.5, stiffness: float = 0.2, phase: float = 0.0) -> Cart:
    return Cart(damping, stiffness, phase)


def snap(gain: float = 2.0) -> Snap:
    return Snap(gain)
