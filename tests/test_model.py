"""The model protocol and ``package.module:factory`` loading (firmware_py.model)."""

from __future__ import annotations

import pytest

from firmware_py.model import Model, build_model, load_factory
from sitl.models import PaperAgent2, paper_agent


def test_load_factory_resolves_an_import_path():
    assert load_factory("sitl.models:paper_agent") is paper_agent


@pytest.mark.parametrize(
    ("path", "message"),
    [
        ("sitl.models.paper_agent", "must be 'package.module:factory'"),
        (42, "must be 'package.module:factory'"),
        ("no_such_module_xyz:f", "cannot import 'no_such_module_xyz'"),
        ("sitl.models:no_such_factory", "has no attribute 'no_such_factory'"),
    ],
)
def test_load_factory_errors_name_the_path(path, message):
    with pytest.raises(ValueError, match="model") as info:
        load_factory(path)
    assert message in str(info.value)


def test_build_model_calls_the_factory_with_its_arguments():
    model = build_model("sitl.models:paper_agent", {"index": 2})
    assert isinstance(model, PaperAgent2) and isinstance(model, Model)
    assert build_model("sitl.models:double_integrator", None).m == 1


def test_build_model_reports_bad_arguments():
    with pytest.raises(ValueError, match="bad model_args"):
        build_model("sitl.models:paper_agent", {"idx": 2})


class NoD:
    n = 2

    def f(self, x):
        return 0.0

    def g(self, x):
        return 1.0


class WithN:
    def __init__(self, n, m=1):
        self.n, self.m = n, m

    def f(self, x):
        return 0.0

    def g(self, x):
        return 1.0

    def d(self, x, t):
        return 0.0


def no_d():
    return NoD()


def with_n(n, m=1):
    return WithN(n, m)


@pytest.mark.parametrize(
    ("factory", "kwargs", "message"),
    [
        ("no_d", {}, "no method d()"),
        ("with_n", {"n": 0}, "n must be an int >= 1"),
        ("with_n", {"n": 2.0}, "n must be an int >= 1"),
        ("with_n", {"n": True}, "n must be an int >= 1"),
        ("with_n", {"n": 2, "m": 0}, "m must be an int >= 1"),
        ("with_n", {"n": 2, "m": False}, "m must be an int >= 1"),
    ],
)
def test_build_model_checks_what_the_factory_returns(factory, kwargs, message):
    with pytest.raises(ValueError, match=message):
        build_model(f"{__name__}:{factory}", kwargs)


def test_a_user_model_from_a_test_module_builds():
    model = build_model(f"{__name__}:with_n", {"n": 4, "m": 2})
    assert (model.n, model.m) == (4, 2)
