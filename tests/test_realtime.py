"""Tests of firmware_py.realtime. SCHED_FIFO is only ever tried in a child process, so a
runaway spin at RT priority can never take the test runner (or a 2-core machine) with it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from firmware_py.realtime import describe_scheduling, restore_scheduling, try_realtime

linux_only = pytest.mark.skipif(
    not hasattr(os, "sched_setscheduler"), reason="needs Linux scheduling calls"
)


def run_child(code: str) -> dict:
    completed = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert completed.returncode == 0, completed.stderr
    return json.loads(completed.stdout.strip().splitlines()[-1])


@pytest.fixture
def restored_scheduling():
    before = describe_scheduling()
    yield before
    restore_scheduling(before)
    assert describe_scheduling().get("sched") == before.get("sched")


@linux_only
def test_describe_scheduling_reports_this_thread():
    info = describe_scheduling()
    assert info["sched"] == "SCHED_OTHER"
    assert info["policy"] == os.sched_getscheduler(0)
    assert info["cpus"] == sorted(os.sched_getaffinity(0))


@linux_only
def test_nothing_requested_changes_nothing(restored_scheduling):
    report = try_realtime()
    assert report["reason"] == "not requested"
    assert report["sched"] == restored_scheduling["sched"]
    assert report["cpus"] == restored_scheduling["cpus"]
    assert report["mlock"] is False
    assert report["previous"] == restored_scheduling


@linux_only
@pytest.mark.parametrize(
    ("kwargs", "reason_key"),
    [
        ({"priority": 1000}, "reason"),
        ({"priority": 0}, "reason"),
        ({"priority": "high"}, "reason"),
        ({"priority": True}, "reason"),
        ({"cpus": []}, "cpus_reason"),
        ({"cpus": [100_000]}, "cpus_reason"),
        ({"cpus": ["a"]}, "cpus_reason"),
        ({"cpus": [-1]}, "cpus_reason"),
        ({"timer_slack_ns": 0}, "timer_slack_reason"),
        ({"timer_slack_ns": -5}, "timer_slack_reason"),
    ],
)
def test_bad_requests_are_reported_not_raised(restored_scheduling, kwargs, reason_key):
    report = try_realtime(**kwargs)
    assert isinstance(report[reason_key], str) and report[reason_key]
    assert report["sched"] == "SCHED_OTHER"
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert report["cpus"] == restored_scheduling["cpus"]


@linux_only
def test_affinity_applied_and_restored(restored_scheduling):
    first_cpu = restored_scheduling["cpus"][0]
    report = try_realtime(cpus=[first_cpu])
    assert "cpus_reason" not in report
    assert report["cpus"] == [first_cpu]
    assert sorted(os.sched_getaffinity(0)) == [first_cpu]
    restored = restore_scheduling(report["previous"])
    assert restored["reasons"] == {}
    assert restored["cpus"] == restored_scheduling["cpus"]


@linux_only
def test_timer_slack_applied_and_restored(restored_scheduling):
    if "timer_slack_ns" not in restored_scheduling:
        pytest.skip("prctl not available")
    report = try_realtime(timer_slack_ns=1000)
    assert "timer_slack_reason" not in report
    assert report["timer_slack_ns"] == 1000
    restore_scheduling(report["previous"])
    assert describe_scheduling()["timer_slack_ns"] == restored_scheduling["timer_slack_ns"]


@linux_only
def test_fifo_in_child_reports_what_it_applied():
    report = run_child(
        """
        import json, os
        from firmware_py.realtime import restore_scheduling, try_realtime
        cpu = sorted(os.sched_getaffinity(0))[-1]
        report = try_realtime(priority=1, cpus=[cpu])
        report["actual_policy_is_fifo"] = os.sched_getscheduler(0) == os.SCHED_FIFO
        report["actual_cpus"] = sorted(os.sched_getaffinity(0))
        report["asked_cpu"] = cpu
        report["restored"] = restore_scheduling(report["previous"])
        report["policy_after_restore"] = os.sched_getscheduler(0)
        print(json.dumps(report))
        """
    )
    assert report["actual_policy_is_fifo"] == (report["sched"] == "SCHED_FIFO")
    if report["sched"] == "SCHED_FIFO":
        assert report["priority"] == 1
        assert "reason" not in report
    else:
        assert report["reason"]  # e.g. EPERM without CAP_SYS_NICE
    assert report["actual_cpus"] == report["cpus"]
    assert report["cpus"] == [report["asked_cpu"]] or report["cpus_reason"]
    assert report["restored"]["sched"] == "SCHED_OTHER"
    assert report["policy_after_restore"] == os.SCHED_OTHER


@linux_only
def test_loop_runs_under_realtime_settings_in_child():
    report = run_child(
        """
        import json, os
        from firmware_py.loop import FixedStepLoop
        from firmware_py.realtime import try_realtime
        applied = try_realtime(priority=1, cpus=[sorted(os.sched_getaffinity(0))[-1]],
                               lock_memory=True, timer_slack_ns=1000)
        stats = FixedStepLoop(0.001).run(lambda k, t: None, max_steps=50)
        print(json.dumps({"applied": applied, "stats": stats.as_dict()}))
        """
    )
    assert report["stats"]["steps"] == 50
    applied = report["applied"]
    assert applied["mlock"] is True or applied["mlock_reason"]
    assert applied["sched"] == "SCHED_FIFO" or applied["reason"]
