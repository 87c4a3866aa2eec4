"""The virtual leader's reference and its derivatives, Assumption 4 (sitl.leader)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sitl.leader import LeaderReference


def test_paper_leader_is_2_sin_2t_with_its_derivatives():
    ref = LeaderReference(3, amplitude=2.0, omega=2.0)
    t = 0.37
    out = ref.derivatives(t, [0.0] * 4)
    s, c = math.sin(2 * t), math.cos(2 * t)
    assert out == pytest.approx([2 * s, 4 * c, -8 * s, -16 * c], rel=1e-14)


@given(
    st.floats(0.0, 20.0),
    st.floats(0.1, 3.0),
    st.floats(0.2, 5.0),
    st.floats(-3.0, 3.0),
    st.integers(1, 5),
)
def test_derivatives_agree_with_central_differences(t, amp, w, phase, n):
    ref = LeaderReference(n, amplitude=amp, omega=w, phase=phase, offset=0.7)
    h = 1e-5
    now = ref.derivatives(t, [0.0] * (n + 1))
    ahead = ref.derivatives(t + h, [0.0] * (n + 1))
    behind = ref.derivatives(t - h, [0.0] * (n + 1))
    assert now[0] == pytest.approx(amp * math.sin(w * t + phase) + 0.7, rel=1e-12, abs=1e-12)
    for k in range(1, n + 1):
        fd = (ahead[k - 1] - behind[k - 1]) / (2 * h)
        assert now[k] == pytest.approx(fd, rel=1e-6, abs=1e-6 * amp * w**k)


def test_multi_axis_layout_is_axis_major():
    # A circle in x, y (a quarter turn apart) and a constant altitude.
    ref = LeaderReference(
        2,
        m=3,
        amplitude=[1.0, 1.0, 0.0],
        omega=[0.5, 0.5, 0.5],
        phase=[math.pi / 2, 0.0, 0.0],
        offset=[0.0, 0.0, -10.0],
    )
    t = 1.3
    out = ref.derivatives(t, [0.0] * 9)
    for axis, (pos, vel, acc) in enumerate(
        [
            (math.cos(0.5 * t), -0.5 * math.sin(0.5 * t), -0.25 * math.cos(0.5 * t)),
            (math.sin(0.5 * t), 0.5 * math.cos(0.5 * t), -0.25 * math.sin(0.5 * t)),
            (-10.0, 0.0, 0.0),
        ]
    ):
        assert out[axis * 3 : axis * 3 + 3] == pytest.approx([pos, vel, acc], abs=1e-14)
    # The radius of the circle stays 1 (Assumption 4: bounded derivatives).
    assert math.hypot(out[0], out[3]) == pytest.approx(1.0)


def test_constant_kind_has_zero_derivatives():
    ref = LeaderReference(3, kind="constant", amplitude=5.0, offset=1.5)
    assert ref.derivatives(2.0, [9.0] * 4) == [1.5, 0.0, 0.0, 0.0]


def test_derivatives_write_into_the_given_buffer():
    buf = [0.0] * 4
    assert LeaderReference(3).derivatives(0.5, buf) is buf


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "square"}, "leader.kind"),
        ({"m": 2, "amplitude": [1.0]}, "leader.amplitude needs 2 values"),
        ({"omega": math.nan}, "leader.omega must be finite"),
        ({"phase": math.inf}, "leader.phase must be finite"),
        ({"offset": True}, "leader.offset must be finite"),
        ({"amplitude": "1"}, "leader.amplitude must be finite"),
    ],
)
def test_invalid_settings_name_the_key(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LeaderReference(3, **kwargs)


def test_from_mapping_rejects_unknown_keys():
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['freq'\]"):
        LeaderReference.from_mapping(3, 1, {"kind": "sine", "freq": 1.0})
    ref = LeaderReference.from_mapping(3, 1, {"amplitude": 2.0, "omega": 2.0})
    assert ref.amplitude == [2.0] and ref.omega == [2.0]
