"""A controller behind a time budget: its steps run in a supervised worker process.

The service asks for a step and waits at most the budget. A step that overruns is answered with
the fallback (the last plan's voltages for this step, else zero) and the worker keeps solving;
the next step waits (again at most the budget) for that late answer before it asks anew, so a
lockstep run never races ahead on fallbacks. A worker still busy ``kill_after_s`` after its step
began (by default four budgets, at least 2 s), or found dead, is replaced at the next step: that
step is answered with the fallback, and a fresh worker is started and reset. In lockstep the
steps after it wait for the fresh worker's reset (at most RESET_TIMEOUT_S, answering nothing
meanwhile: the twin's watchdog covers the wait) and are answered by the controller; in realtime,
where the clock does not wait, they are answered with the fallback until it is ready. A solver
stuck in native code, deaf to signals, therefore costs a process, never the service, and never
a lockstep run's outcome.

A controller class that declares ``isolate = False`` (nothing in its step can block) runs inline.
The messages over the pipe: ``controller_service.worker_messages``.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import time
from dataclasses import dataclass

import numpy as np

from controller_service import registry
from controller_service.base import Command, Diagnostics, Observation
from controller_service.childproc import become_child
from controller_service.worker_messages import Answer, FromWorker, Ready, Reset, ResetFailed, Step, StepFailed
from nanowire_core.ratelog import RateLimitedLog

log = logging.getLogger("controller_service.worker")

POLL_S = 0.05  # the service's waits are sliced so that a stop request is seen at once
RESET_TIMEOUT_S = 300.0  # building a solver for a large array may take minutes
KILL_AFTER_MIN_S = 2.0  # a worker busy this long (and KILL_AFTER_BUDGETS budgets) is replaced
KILL_AFTER_BUDGETS = 4


class WorkerError(RuntimeError):
    pass


def _worker_main(conn, name: str, parent_pid: int) -> None:
    if not become_child(parent_pid):
        return
    from nanowire_core.scenario import Scenario

    controller = registry.create(name)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if isinstance(msg, Reset):
                controller.reset(Scenario.from_dict(msg.scenario, source="the twin"))
                conn.send(Ready(msg.reset_id))
            elif isinstance(msg, Step):
                _send_answer(conn, Answer.of(msg.observation.step, controller.step(msg.observation)))
        except Exception as exc:  # reported to the service, which falls back
            text = f"{type(exc).__name__}: {exc}"
            conn.send(StepFailed(msg.observation.step, text) if isinstance(msg, Step) else
                      ResetFailed(msg.reset_id, text))  # fmt: skip


def _send_answer(conn, answer: Answer) -> None:
    try:
        conn.send(answer)  # pickled whole before anything is written: a failure leaves the pipe clean
    except (pickle.PicklingError, TypeError, AttributeError) as exc:  # an extra that cannot be pickled
        conn.send(answer.without_extra(f"{type(exc).__name__}: {exc}"))


@dataclass
class StepResult:
    command: Command
    fallback: bool = False  # the command is a fallback (the service's or the controller's own), not its answer

    def __post_init__(self) -> None:
        self.fallback = self.fallback or self.command.diagnostics.fallback


class SupervisedController:
    """Runs controller ``name`` and holds it to a budget per step."""

    def __init__(self, name: str, kill_after_s: float | None = None, stop=None) -> None:
        self.name = name
        self.kill_after_s = kill_after_s
        self._stop = stop or (lambda: False)
        self.inline = not registry.controller_class(name).isolate
        self._ctx = mp.get_context("spawn")  # no fork of a process that runs Zenoh threads
        self._proc = None
        self._conn = None
        self._busy_since: float | None = None
        self._busy_step: int | None = None
        self._ready = False
        self._reset_id = 0
        self._reset_deadline = 0.0
        self._scenario: dict | None = None
        self._lockstep = True
        self._m = 0
        self._bound = 0.0
        self._plan: tuple[int, np.ndarray] | None = None  # (first step, rows of voltages)
        self.restarts = 0
        self._dead = False
        self._log = RateLimitedLog(log)
        self.reset_error: str | None = None
        self._inline = registry.create(name) if self.inline else None

    # ---- lifecycle ----

    def reset(self, scenario, lockstep: bool | None = None) -> None:
        """Reset for a run; blocks until the controller is ready (the reset has no budget but
        RESET_TIMEOUT_S, and a stop request ends the wait). ``lockstep`` (default: the scenario's
        mode) says whether steps after a worker's replacement wait for the fresh worker."""
        self._m = scenario.n_electrodes
        self._bound = scenario.device.u_bound_V
        self._lockstep = scenario.run.mode != "realtime" if lockstep is None else lockstep
        self._plan = None
        if self.inline:
            self._inline.reset(scenario)
            return
        self._scenario = scenario.to_dict()
        if self._proc is None or not self._proc.is_alive() or self._busy_since is not None:
            self._restart(reset=False)
        self._send_reset()
        while not self._ready:
            if self._stop():
                raise WorkerError("stopped")
            if time.monotonic() > self._reset_deadline:
                raise WorkerError(f"controller {self.name} did not reset within {RESET_TIMEOUT_S:g} s")
            if self.reset_error:
                raise WorkerError(f"controller {self.name} could not reset: {self.reset_error}")
            if not self._proc.is_alive():
                raise WorkerError(f"the worker of controller {self.name} died during reset "
                                  f"(exit code {self._proc.exitcode})")  # fmt: skip
            self._drain(POLL_S)

    def close(self) -> None:
        if self._proc is not None:
            self._kill()

    def _start(self) -> None:
        self._dead = False
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_worker_main, args=(child, self.name, os.getpid()),
                                       name=f"controller-{self.name}", daemon=True)  # fmt: skip
        self._proc.start()
        child.close()
        self._conn = parent
        self._busy_since = self._busy_step = None
        self._ready = False

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        proc.kill()  # SIGKILL: a worker stuck in native code hears nothing else
        proc.join(1.0)

    def _restart(self, reset: bool = True) -> None:
        if self._proc is not None:
            self._kill()
            self.restarts += 1
        self._start()
        if reset and self._scenario is not None:
            self._send_reset()

    def _send_reset(self) -> None:
        self._reset_id += 1
        self._ready = False
        self.reset_error = None
        self._reset_deadline = time.monotonic() + RESET_TIMEOUT_S
        try:
            self._conn.send(Reset(self._scenario, self._reset_id))
        except (OSError, EOFError, ValueError):
            self._dead = True

    # ---- steps ----

    def step(self, obs: Observation, budget_s: float) -> StepResult:
        """The controller's command within budget_s, else the fallback (in lockstep, a step after
        a replacement waits for the fresh worker first)."""
        if self.inline:
            return self._step_inline(obs)
        deadline = time.monotonic() + budget_s
        kill_after = self.kill_after_s or max(KILL_AFTER_MIN_S, KILL_AFTER_BUDGETS * budget_s)
        unable = self._await_late_answer(obs, deadline, kill_after)
        resetting = not self._ready
        unable = unable or self._check_worker(obs)
        if unable is not None:
            return unable
        if resetting:  # waited for a fresh worker's reset: the budget is for the step itself
            deadline = time.monotonic() + budget_s
        if not self._send(Step.of(obs)):
            return self._fallback(obs, "died", "worker gone: replaced")
        self._busy_since, self._busy_step = time.monotonic(), obs.step
        while True:
            reply = self._drain(min(POLL_S, max(0.0, deadline - time.monotonic())), want_step=obs.step)
            if reply is not None:
                return reply
            if self._dead:
                self._restart()
                return self._fallback(obs, "died", "worker died during the step: replaced")
            if self._stop() or time.monotonic() >= deadline:
                return self._fallback(obs, "budget", f"over the step budget of {budget_s:g} s")

    def _step_inline(self, obs: Observation) -> StepResult:
        try:
            cmd = self._inline.step(obs)
        except Exception as exc:  # a controller's bug is a fallback, not the service's end
            return self._fallback(obs, "failed", f"controller failed: {type(exc).__name__}: {exc}")
        self._keep_plan(obs.step, cmd.plan_u_V)
        return StepResult(cmd)

    def _await_late_answer(self, obs: Observation, deadline: float, kill_after: float) -> StepResult | None:
        """Wait (within the budget) for the answer to a step already covered by a fallback; a
        worker busy over kill_after is replaced. None: the worker is free (or gone)."""
        while self._busy_since is not None and not self._dead:
            if time.monotonic() - self._busy_since > kill_after:
                stuck = self._busy_step
                self._restart()
                return self._fallback(obs, "stuck", f"worker stuck in step {stuck} for over {kill_after:g} s: replaced")
            if self._stop() or time.monotonic() >= deadline:
                return self._fallback(obs, "busy", f"controller still solving step {self._busy_step}")
            self._drain(min(POLL_S, max(0.0, deadline - time.monotonic())))
        return None

    def _check_worker(self, obs: Observation) -> StepResult | None:
        """A fallback if the worker cannot take this step: dead (replaced), failed its reset, or
        resetting (in lockstep waited for first). None: ready."""
        if self._dead or not self._proc.is_alive():
            code = self._proc.exitcode
            self._restart()
            return self._fallback(obs, "died", f"worker died (exit code {code}): replaced")
        if not self._ready:
            self._drain(0.0)
            if not self._ready and self._lockstep and not self.reset_error:
                unable = self._await_reset(obs)
                if unable is not None:
                    return unable
        if self.reset_error:
            return self._fallback(obs, "reset", f"controller could not reset: {self.reset_error}")
        if not self._ready:
            return self._fallback(obs, "resetting", "controller resetting")
        return None

    def _await_reset(self, obs: Observation) -> StepResult | None:
        """Lockstep: wait for the fresh worker's reset, answering nothing, until its deadline; a
        worker that dies or overruns it is replaced (and this step falls back)."""
        while not self._ready and not self.reset_error:
            if self._stop():
                return self._fallback(obs, "resetting", "controller resetting; stopping")
            if self._dead or not self._proc.is_alive():
                code = self._proc.exitcode
                self._restart()
                return self._fallback(obs, "died", f"worker died during its reset (exit code {code}): replaced")
            if time.monotonic() > self._reset_deadline:
                self._restart()
                return self._fallback(obs, "stuck", f"worker not reset within {RESET_TIMEOUT_S:g} s: replaced")
            self._drain(POLL_S)
        return None

    def _send(self, msg: Step) -> bool:
        """Send to the worker; a broken pipe restarts it (False)."""
        try:
            self._conn.send(msg)
            return True
        except (OSError, EOFError, ValueError):
            self._restart()
            return False

    def _drain(self, timeout: float, want_step: int | None = None) -> StepResult | None:
        """Read what the worker sent; returns the answer to want_step if it came."""
        try:
            if not self._conn.poll(timeout):
                return None
            while True:
                result = self._take(self._conn.recv(), want_step)
                if result is not None or not self._conn.poll(0):
                    return result
        except (EOFError, OSError):  # the worker is gone
            self._dead = True
            return None

    def _take(self, msg: FromWorker, want_step: int | None) -> StepResult | None:
        if isinstance(msg, Ready):
            self._ready = msg.reset_id == self._reset_id
            return None
        if isinstance(msg, ResetFailed):
            if msg.reset_id == self._reset_id:
                self.reset_error = msg.error
            return None
        if msg.step == self._busy_step:
            self._busy_since = self._busy_step = None
        if isinstance(msg, Answer):
            self._keep_plan(msg.step, msg.command.plan_u_V)  # a late answer's plan still holds for the steps ahead
        if msg.step != want_step:
            return None  # a late answer to a step already covered by the fallback
        if isinstance(msg, StepFailed):
            return self._fallback_for(msg.step, "failed", f"controller failed: {msg.error}")
        return StepResult(msg.command)

    def _keep_plan(self, step: int, plan) -> None:
        if plan is not None and np.ndim(plan) == 2 and np.shape(plan)[1] == self._m and np.all(np.isfinite(plan)):
            self._plan = (step + 1, np.clip(np.asarray(plan, dtype=float), -self._bound, self._bound))

    def _fallback(self, obs: Observation, kind: str, why: str) -> StepResult:
        return self._fallback_for(obs.step, kind, why)

    def _fallback_for(self, step: int, kind: str, why: str) -> StepResult:
        if self._plan is not None and 0 <= step - self._plan[0] < len(self._plan[1]):
            u, source = self._plan[1][step - self._plan[0]], "the last plan"
        else:
            u, source = np.zeros(self._m), "zero volts"
        self._log.warn(kind, f"controller {self.name} step {step}: {why}; {source}")
        diag = Diagnostics(0.0, None, f"fallback: {why}; {source}", fallback=True)
        return StepResult(Command(u.copy(), 1.0, diag), True)
