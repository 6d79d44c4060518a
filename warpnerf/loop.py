"""The training loop shared by generation and the direct fit: step, guard, log, checkpoint.

A ``Task`` (``generation.Generation``, ``fit.Fit``) computes one step's losses; ``Loop`` does
the rest of every step: sums the losses in order, backward, the learning-rate decay
``lr(step) = lr * lr_decay ** (step / steps)``, the optimizer step, the representation's
sampler update, the task's step hooks (the size hold), and then, outside the step's time, the
metrics line (every ``log_every`` steps, the last, and every step a hook wrote into), the
between-steps hooks (the viewer) and a checkpoint (at the start, every ``checkpoint_every``
steps or ``checkpoint_seconds`` of wall time, whichever comes first, and at the end).

Interrupts: SIGINT and SIGTERM let the step in flight finish, write a checkpoint and raise
``Interrupted`` (a second signal stops at once). Divergence (docs/reliability.md): a step whose
loss or gradient is not finite is not applied (``skipped``); ``max_skipped`` of them in a row, a
loss above the task's ``loss_bound()``, an opacity saturated on every ray, or parameters that
an update made non-finite roll the run back to its last checkpoint with every learning rate
halved, at most ``max_rollbacks`` times; then ``Diverged``.
"""

from __future__ import annotations

import signal
import statistics
import threading
import time
from collections.abc import Callable
from typing import Protocol

import torch
from tqdm import tqdm

from warpnerf.step import StepResult


class Task(Protocol):
    """What ``Loop`` trains (module docstring)."""

    representation: object
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    step: int
    steps: int
    elapsed_s: float
    #: Factor every learning rate reaches at the end of the run (1: constant).
    lr_decay: float
    #: Hooks with ``after_step(step, record) -> bool``, run after the update; True: they wrote
    #: into the record, whose line is then logged whatever the step.
    step_hooks: list
    #: The guard's counters (``new_guard``), saved in the checkpoint.
    guard: dict
    #: Why the run stopped before its last step (a step hook sets it), or None.
    stop_reason: str | None

    def compute(self) -> StepResult: ...

    def observe(self, record: dict) -> None: ...

    def loss_bound(self) -> float: ...

    def save(self) -> None: ...

    def restore(self) -> int | None: ...


#: ``hook(task, record, log)``: called once before the first step (record None) and after every
#: step's metrics line; ``log(row)`` appends a line to the metrics.
BetweenSteps = Callable[[object, dict | None, Callable[[dict], None]], None]


def new_guard() -> dict:
    """The guard's counters of a fresh run."""
    return {"skipped": 0, "rollbacks": 0, "lr_scale": 1.0}


class Interrupted(Exception):
    """SIGINT or SIGTERM stopped the run after ``step`` steps; its checkpoint is written."""

    def __init__(self, step: int, signum: int) -> None:
        super().__init__(f"interrupted at step {step}")
        self.step, self.signum = step, signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class Diverged(Exception):
    """The run diverged past its rollbacks; its last good checkpoint is at step ``last_good``."""

    def __init__(self, step: int, reason: str, last_good: int | None) -> None:
        good = "none" if last_good is None else f"step {last_good}"
        super().__init__(f"diverged at step {step} ({reason}); last good checkpoint: {good}")
        self.step, self.reason, self.last_good = step, reason, last_good


class _Skip(Exception):
    """A step that is not applied (non-finite loss or gradient)."""


class _Rollback(Exception):
    """A step after which the run goes back to its last checkpoint."""


def total_loss(losses: dict[str, torch.Tensor]) -> torch.Tensor:
    """The sum of the losses in their order."""
    total = None
    for value in losses.values():
        total = value if total is None else total + value
    return total


def _finite(tensors: list[torch.Tensor]) -> bool:
    if not tensors:
        return True
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(tensors))).all())


class Loop:
    """Runs a task's remaining steps (module docstring).

    Args:
        task: the run. log: appends one metrics row (``RunFolder.metrics_writer``).
        log_every: steps between metrics lines. checkpoint_every: steps between checkpoints.
        checkpoint_seconds: wall time between checkpoints at most.
        max_skipped: non-finite steps in a row before a rollback. max_rollbacks: rollbacks
            before ``Diverged``.
        hook: between-steps hook (``BetweenSteps``), e.g. the viewer.
        progress: show a tqdm bar. postfix: record keys the bar shows beside s/step.
        desc: the bar's label.
    """

    def __init__(
        self,
        task: Task,
        log: Callable[[dict], None],
        *,
        log_every: int,
        checkpoint_every: int,
        checkpoint_seconds: float = 60.0,
        max_skipped: int = 5,
        max_rollbacks: int = 3,
        hook: BetweenSteps | None = None,
        progress: bool = True,
        postfix: tuple[str, ...] = ("loss", "t_max"),
        desc: str = "",
    ) -> None:
        self.task, self.log, self.hook = task, log, hook
        self.log_every, self.checkpoint_every = log_every, checkpoint_every
        self.checkpoint_seconds = checkpoint_seconds
        self.max_skipped, self.max_rollbacks = max_skipped, max_rollbacks
        self.progress, self.postfix, self.desc = progress, postfix, desc
        scale = task.guard["lr_scale"]
        self._base_lrs = [group["lr"] / scale for group in task.optimizer.param_groups]
        self.times: list[float] = []
        self._must_log = False
        self._in_row = 0
        self._signal: int | None = None
        self._saved_at = time.monotonic()
        self._last_good: int | None = None

    # ------------------------------------------------------------------ one step

    def step(self) -> dict | None:
        """One optimizer step of the task; its record (with ``s_per_step``), or None for a step
        that was skipped or rolled back (its row is logged)."""
        start = time.perf_counter()
        try:
            record = self._step()
        except _Skip as skip:
            return self._skipped(str(skip))
        except _Rollback as why:
            return self._rollback(str(why))
        self._in_row = 0
        self.times.append(time.perf_counter() - start)
        self.task.elapsed_s += self.times[-1]
        record["s_per_step"] = self.times[-1]
        return record

    def _step(self) -> dict:
        task = self.task
        try:
            result = task.compute()
        except FloatingPointError as err:  # the prior's prediction went non-finite
            raise _Skip(f"non-finite prediction: {err}") from None
        loss = total_loss(result.losses)
        if not bool(torch.isfinite(loss.detach())):
            raise _Skip("non-finite loss")
        task.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for g in task.optimizer.param_groups for p in g["params"]]
        if not _finite([p.grad for p in params if p.grad is not None]):
            raise _Skip("non-finite gradient")
        self._check_blow_up(float(loss.detach()), result.record)
        scale = task.lr_decay ** (task.step / task.steps) * task.guard["lr_scale"]
        for group, base in zip(task.optimizer.param_groups, self._base_lrs, strict=True):
            group["lr"] = base * scale
        task.optimizer.step()
        if not _finite([p.detach() for p in params]):
            raise _Rollback("non-finite parameters after the update")
        task.representation.update(task.step, task.generator)
        task.step += 1
        record = {"step": task.step, "loss": float(loss.detach()), **result.record}
        for name, value in result.losses.items():
            if name != "sds":
                record[f"loss_{name}"] = float(value.detach())
        record["occupied"] = task.representation.occupied_fraction
        record["occupied_field"] = task.representation.field_fraction
        record.update(task.representation.log_fields())
        task.observe(record)
        # a hook that wrote into the record has its line logged whatever the step
        self._must_log = any([hook.after_step(task.step, record) for hook in task.step_hooks])
        return record

    def _check_blow_up(self, loss: float, record: dict) -> None:
        bound = self.task.loss_bound()
        if loss > bound:
            raise _Rollback(f"loss {loss:.3g} above its bound {bound:.3g}")
        if record.get("opacity_min", 0.0) > 0.999:
            raise _Rollback("opacity saturated on every ray")

    def _skipped(self, reason: str) -> None:
        task = self.task
        task.optimizer.zero_grad(set_to_none=True)
        task.guard["skipped"] += 1
        self._in_row += 1
        self.log({"step": task.step, "event": "skipped", "reason": reason})
        if self._in_row >= self.max_skipped:
            return self._rollback(f"{self._in_row} non-finite steps in a row: {reason}")
        return None

    def _rollback(self, reason: str) -> None:
        task = self.task
        at, guard = task.step, dict(task.guard)
        if guard["rollbacks"] >= self.max_rollbacks:
            raise Diverged(at, reason, self._last_good)
        step = task.restore()
        if step is None:  # nothing to go back to
            raise Diverged(at, reason, None)
        guard["rollbacks"] += 1
        guard["lr_scale"] *= 0.5
        task.guard, self._in_row = guard, 0
        self.log(
            {
                "step": at,
                "event": "rollback",
                "to": step,
                "reason": reason,
                "lr_scale": guard["lr_scale"],
            }
        )
        return None

    # ------------------------------------------------------------------ the run

    def run(self, stop_after: int | None = None) -> list[float]:
        """Train to the task's last step (module docstring); ``stop_after`` (tests) stops after
        that many steps of this call as if killed, without a final checkpoint. Returns the step
        times.

        Raises:
            Interrupted: a SIGINT or SIGTERM (the checkpoint is written first).
            Diverged: the run diverged past its rollbacks.
        """
        task = self.task
        bar = tqdm(total=task.steps, initial=task.step, disable=not self.progress, desc=self.desc)
        previous = self._catch_signals()
        try:
            if task.step == 0:
                self._save()  # something to roll back to, and to resume from
            self._last_good = task.step
            if self.hook is not None:
                self.hook(task, None, self.log)
            while task.step < task.steps and task.stop_reason is None:
                record = self.step()
                if record is None:
                    bar.n = task.step
                    continue
                bar.update(1)
                self._log(record, bar)
                if self.hook is not None:
                    self.hook(task, record, self.log)
                if stop_after is not None and len(self.times) >= stop_after:
                    return self.times
                self._checkpoint()
        finally:
            bar.close()
            self._restore_signals(previous)
        self._save()
        return self.times

    def _checkpoint(self) -> None:
        task = self.task
        if self._signal is not None:
            self._save()
            raise Interrupted(task.step, self._signal)
        due = task.step % self.checkpoint_every == 0
        late = time.monotonic() - self._saved_at >= self.checkpoint_seconds
        if (due or late) and task.step < task.steps:
            self._save()

    def _save(self) -> None:
        self.task.save()
        self._saved_at = time.monotonic()
        self._last_good = self.task.step

    def _catch_signals(self) -> dict | None:
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame) -> None:
            if self._signal is not None:  # a second signal: stop now
                raise KeyboardInterrupt
            self._signal = signum

        return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def _restore_signals(previous: dict | None) -> None:
        for signum, handler in (previous or {}).items():
            signal.signal(signum, handler)

    def _log(self, record: dict, bar) -> None:
        step = self.task.step
        if step % self.log_every and step != self.task.steps and not self._must_log:
            return
        self.log(record)
        shown = {k: f"{record[k]:.3g}" for k in self.postfix if k in record}
        bar.set_postfix(**shown, s_step=f"{statistics.median(self.times[-20:]):.3f}")


#: What the regularisers can add to a sane step's loss, at most (entropy 100 x ln 2 and the
#: other weights x ~1 are far below it).
REGULARISER_SLACK = 1.0e4


def sds_loss_bound(channels: int, side: int, guidance: float, perp_neg: float = 0.0) -> float:
    """An upper bound of a sane step's loss per camera (docs/reliability.md).

    The SDS loss is ``0.5 ||w(t) (eps_hat - eps)||^2`` per camera with ``w <= 1``. If the
    prior's predictions stay within ``SPREAD`` (10) standard deviations of unit noise, then
    ``|eps_u|, |eps| <= SPREAD``, ``|eps_c - eps_u| <= 2 SPREAD`` and Perp-Neg's perpendicular
    part ``<= 4 SPREAD``, so ``|eps_hat - eps| <= SPREAD (2 + s (2 + 4 w))`` per element for
    guidance ``s`` and Perp-Neg weight ``w``, and the loss is at most
    ``0.5 C h w (SPREAD (2 + s (2 + 4 w)))^2``, plus ``REGULARISER_SLACK``.
    """
    per_element = SPREAD * (2.0 + guidance * (2.0 + 4.0 * perp_neg))
    return 0.5 * channels * side * side * per_element**2 + REGULARISER_SLACK


SPREAD = 10.0
