"""The SITL vehicle's failsafe: what the plant does when an agent's commands stop.

Used by the plant wherever it runs (``tools.processes.PlantProcess`` in real time and
lockstep, ``sitl.simulator`` in-process), so a killed agent, a stalled one or lost
commands (``--cmd-loss``) brake the vehicle the same way in every mode.
"""

from __future__ import annotations

import math

from firmware_py.model import Model

from .scenario import Scenario

DEFAULT_CMD_TIMEOUT_S = 0.1


class CmdFailsafe:
    """What a SITL vehicle does when its agent's commands stop (realtime plant).

    A real autopilot keeps flying when its companion computer dies (PX4's offboard-loss
    failsafe holds position). The paper's agents have no inner loop and are open-loop
    unstable (finite escape time), so holding the dead agent's last u would throw the
    vehicle away before a restart is back. After ``timeout_s`` without a new command the
    plant applies the brake the firmware's own hold uses, u = (-f - sum_{k>=1} alpha_k x_k)/g
    per axis (rates and accelerations to zero, the position kept), until commands return.
    """

    def __init__(
        self,
        models: list[Model],
        alphas: list[list[float]],
        n: int,
        m: int,
        dt: float,
        timeout_s: float = DEFAULT_CMD_TIMEOUT_S,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"cmd timeout must be > 0, got {timeout_s!r}")
        self.models = models
        self.alphas = alphas
        self.n, self.m = n, m
        self.timeout_steps = max(1, round(timeout_s / dt))
        self.active = [False] * len(models)
        self.steps = 0  # periods spent in the failsafe, all agents
        self.events = 0

    def apply(
        self, k: int, last_cmd_step: list[int], x: list[list[float]], u: list[list[float]]
    ) -> list[int]:
        """Overwrite ``u[q]`` of every agent silent for the timeout; returns the newly held."""
        started = []
        for q, last in enumerate(last_cmd_step):
            silent = last >= 0 and k - last > self.timeout_steps
            if silent and not self.active[q]:
                self.events += 1
                started.append(q)
            self.active[q] = silent
            if silent:
                self.steps += 1
                self._brake(q, x[q], u[q])
        return started

    def _brake(self, q: int, x: list[float], u: list[float]) -> None:
        n, model, alpha = self.n, self.models[q], self.alphas[q]
        for a in range(self.m):
            xa = x[a * n : (a + 1) * n]
            brake = sum(alpha[k] * xa[k] for k in range(1, n))
            g = model.g(xa)
            value = (-model.f(xa) - brake) / g if g else 0.0
            u[a] = value if math.isfinite(value) else 0.0


def scenario_failsafe(sc: Scenario, timeout_s: float = DEFAULT_CMD_TIMEOUT_S) -> CmdFailsafe:
    """The failsafe of every vehicle of ``sc``, in ``sc.agent_ids`` order."""
    ids = sc.agent_ids
    return CmdFailsafe(
        [sc.models[i] for i in ids],
        [list(sc.controller_params(i).alpha) for i in ids],
        sc.n,
        sc.m,
        sc.dt,
        timeout_s=timeout_s,
    )
