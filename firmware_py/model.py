"""The model protocol: the known structure f_i, g_i of (1) the controller uses.

A scenario names a factory ``package.module:factory`` with keyword arguments;
the factory returns an object with

  * ``n``: the order (the length of the state per axis);
  * ``f(x) -> float`` and ``g(x) -> float``: the known parts of (1), g != 0;
  * ``d(x, t) -> float``: the lumped disturbance, used only by the plant
    (the controller never calls it);
  * optionally ``m`` (default 1): independent axes, each of order n, with f, g
    and d seeing one axis's n-state (``d(x, t, axis)`` when m > 1).

Only ``f`` and ``g`` are part of the firmware; ``d`` is the plant's truth.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Model(Protocol):
    n: int

    def f(self, x: Sequence[float]) -> float: ...

    def g(self, x: Sequence[float]) -> float: ...

    def d(self, x: Sequence[float], t: float) -> float: ...


def load_factory(path: str) -> Any:
    """Resolve ``package.module:factory``; errors name the path and what is wrong."""
    if not isinstance(path, str) or ":" not in path:
        raise ValueError(f"model {path!r} must be 'package.module:factory'")
    module_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"model {path!r}: cannot import {module_name!r}: {exc}") from exc
    try:
        return getattr(module, attr)
    except AttributeError as exc:
        raise ValueError(f"model {path!r}: {module_name!r} has no attribute {attr!r}") from exc


def build_model(path: str, kwargs: Mapping[str, Any] | None = None) -> Model:
    """Call the factory and check that what it returns follows the protocol."""
    factory = load_factory(path)
    try:
        model = factory(**dict(kwargs or {}))
    except TypeError as exc:
        raise ValueError(f"model {path!r}: bad model_args {dict(kwargs or {})}: {exc}") from exc
    for name in ("f", "g", "d"):
        if not callable(getattr(model, name, None)):
            raise ValueError(f"model {path!r}: the object it returns has no method {name}()")
    n = getattr(model, "n", None)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"model {path!r}: n must be an int >= 1, got {n!r}")
    m = getattr(model, "m", 1)
    if not isinstance(m, int) or isinstance(m, bool) or m < 1:
        raise ValueError(f"model {path!r}: m must be an int >= 1, got {m!r}")
    return model
