"""Best-effort real-time settings for the loop's thread: SCHED_FIFO, CPU affinity,
timer slack, locked memory.

Never required and never raising: every function reports what it applied and, for
anything it could not apply, why (an errno name or a short phrase). The loop runs the
same without any of it, only with more jitter.

Scheduling and affinity apply to the calling thread (Linux treats pid 0 as "this
thread"), so call ``try_realtime`` from the thread that will run the loop. A busy loop at
SCHED_FIFO can starve everything else on its CPU (the kernel's RT throttling leaves 5 %),
so give it a CPU of its own with ``cpus`` where the machine has more than one, and hand
the returned ``previous`` entry to ``restore_scheduling`` when done.
"""

from __future__ import annotations

import ctypes
import errno
import os
from typing import Any

_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_MCL_CURRENT = 1
_MCL_FUTURE = 2

_POLICY_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


def _errno_name(error: OSError) -> str:
    return errno.errorcode.get(error.errno or 0, str(error))


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _policy_name(policy: int) -> str:
    return _POLICY_NAMES.get(policy, f"policy {policy}")


def describe_scheduling() -> dict[str, Any]:
    """The calling thread's policy, priority, allowed CPUs and timer slack (ns)."""
    info: dict[str, Any] = {}
    if hasattr(os, "sched_getscheduler"):
        policy = os.sched_getscheduler(0)
        info["policy"] = policy
        info["sched"] = _policy_name(policy)
        info["priority"] = os.sched_getparam(0).sched_priority
    if hasattr(os, "sched_getaffinity"):
        info["cpus"] = sorted(os.sched_getaffinity(0))
    libc = _libc()
    if libc is not None and hasattr(libc, "prctl"):
        slack = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if slack >= 0:
            info["timer_slack_ns"] = int(slack)
    return info


def try_realtime(
    priority: int | None = None,
    cpus: list[int] | None = None,
    *,
    lock_memory: bool = False,
    timer_slack_ns: int | None = None,
) -> dict[str, Any]:
    """Try SCHED_FIFO at ``priority``, pin to ``cpus``, set the timer slack, mlockall.

    Each is attempted only if asked for. Returns e.g. ``{"sched": "SCHED_OTHER",
    "priority": 0, "reason": "EPERM", "cpus": [0, 1], ...}``: the state after the
    attempt, a ``*reason`` key per request that was not applied (``reason`` for the
    policy, ``cpus_reason``, ``timer_slack_reason``, ``mlock_reason``), and ``previous``
    for ``restore_scheduling``.

    ``lock_memory`` is off by default: mlockall(MCL_FUTURE) under a small
    RLIMIT_MEMLOCK makes later allocations fail, which in Python is a MemoryError.
    """
    report: dict[str, Any] = {"previous": describe_scheduling()}
    can_schedule = hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")

    if priority is None:
        report["reason"] = "not requested"
    elif not can_schedule:
        report["reason"] = "unsupported"
    elif isinstance(priority, bool) or not isinstance(priority, int):
        report["reason"] = f"priority must be an int, got {type(priority).__name__}"
    else:
        low = os.sched_get_priority_min(os.SCHED_FIFO)
        high = os.sched_get_priority_max(os.SCHED_FIFO)
        if not low <= priority <= high:
            report["reason"] = f"priority {priority} outside {low}..{high}"
        else:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except OSError as error:
                report["reason"] = _errno_name(error)

    if cpus is not None:
        if not hasattr(os, "sched_setaffinity"):
            report["cpus_reason"] = "unsupported"
        elif not cpus:
            report["cpus_reason"] = "empty cpu list"
        else:
            try:
                os.sched_setaffinity(0, cpus)
            except (OSError, ValueError, TypeError, OverflowError) as error:
                reason = _errno_name(error) if isinstance(error, OSError) else str(error)
                report["cpus_reason"] = reason

    libc = _libc()
    if timer_slack_ns is not None:
        if libc is None or not hasattr(libc, "prctl"):
            report["timer_slack_reason"] = "unsupported"
        elif not isinstance(timer_slack_ns, int) or timer_slack_ns < 1:
            # 0 means "back to the default" to the kernel, not "no slack".
            report["timer_slack_reason"] = "timer_slack_ns must be an int >= 1"
        elif libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0) != 0:
            report["timer_slack_reason"] = errno.errorcode.get(ctypes.get_errno(), "failed")

    report["mlock"] = False
    if lock_memory:
        if libc is None or not hasattr(libc, "mlockall"):
            report["mlock_reason"] = "unsupported"
        elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            report["mlock_reason"] = errno.errorcode.get(ctypes.get_errno(), "failed")
        else:
            report["mlock"] = True

    now = describe_scheduling()
    now.pop("policy", None)
    report.update(now)
    return report


def restore_scheduling(previous: dict[str, Any], *, unlock_memory: bool = False) -> dict[str, Any]:
    """Put back the policy, priority, CPUs and timer slack ``describe_scheduling`` (or
    ``try_realtime(...)["previous"]``) reported. Never raises; returns what it could not
    restore under ``reasons`` (empty when all went back)."""
    reasons: dict[str, str] = {}
    if "policy" in previous and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(
                0, int(previous["policy"]), os.sched_param(int(previous.get("priority", 0)))
            )
        except (OSError, ValueError, TypeError) as error:
            reasons["sched"] = _errno_name(error) if isinstance(error, OSError) else str(error)
    if previous.get("cpus") and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, previous["cpus"])
        except (OSError, ValueError, TypeError) as error:
            reasons["cpus"] = _errno_name(error) if isinstance(error, OSError) else str(error)
    libc = _libc()
    slack = previous.get("timer_slack_ns")
    if isinstance(slack, int) and slack >= 1 and libc is not None and hasattr(libc, "prctl"):
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack), 0, 0, 0) != 0:
            reasons["timer_slack"] = errno.errorcode.get(ctypes.get_errno(), "failed")
    if unlock_memory and libc is not None and hasattr(libc, "munlockall"):
        if libc.munlockall() != 0:
            reasons["mlock"] = errno.errorcode.get(ctypes.get_errno(), "failed")
    result = describe_scheduling()
    result.pop("policy", None)
    result["reasons"] = reasons
    return result
