"""Stop a run when its geometry has stopped changing (``--early-stop``; ``--steps`` is the bound).

The signal is the representation's ``field_fraction``, logged as ``occupied_field``: the share
of space the field occupies at the sampler's last update (for ``ngp`` and ``tensorf`` estimated
from the occupancy grid's fresh densities, not its mask, whose max-EMA trails a field that is
still being carved; for ``nerfacto`` the proposal lattice's share). Every step already measures
it, and it moves smoothly where the renders do not: SDS redraws the noise each step, so renders
keep changing by about 1 % between checks long after the shape has settled (docs/results.md,
"The early stop"). Every ``every`` steps the hook compares the fraction with its value
``window`` steps before:
``change = |occupied - occupied_before| / occupied``. The run stops once the change has stayed
below ``tolerance`` for ``patience`` checks in a row, not before fraction ``min_fraction`` of
``--steps``, and only once the max-t schedule has reached the value it ends the run with (a
constant schedule at once, an anneal when it is over): a schedule is defined over ``--steps``
and a run that stops early has taken its last value.

The hook reads what the step logged and draws nothing from the run's generator, so a run that
stops at step S is, step for step, the first S steps of the run without the stop.
"""

from __future__ import annotations

from dataclasses import dataclass

from warpnerf import _checks

#: The logged field the stop watches: the representation's ``field_fraction``.
SIGNAL = "occupied_field"


@dataclass(frozen=True)
class StopConfig:
    """When a run counts as done (module docstring)."""

    every: int = 50
    """Steps between checks."""
    window: int = 200
    """Steps between the two occupied fractions a check compares (a multiple of every)."""
    tolerance: float = 0.02
    """Relative change of the occupied fraction below which a check counts as calm."""
    patience: int = 3
    """Calm checks in a row that stop the run."""
    min_fraction: float = 0.25
    """No stop before this fraction of ``--steps``."""

    def __post_init__(self) -> None:
        _checks.check_int("every", self.every, low=1)
        _checks.check_int("window", self.window, low=1)
        if self.window % self.every:
            raise ValueError(
                f"window must be a multiple of every ({self.every}), got {self.window}"
            )
        _checks.check_float("tolerance", self.tolerance, low=0.0)
        _checks.check_int("patience", self.patience, low=1)
        _checks.check_float("min_fraction", self.min_fraction, low=0.0, high=1.0)


def relative_change(now: float, before: float) -> float:
    """|now - before| / now (an empty scene that stays empty has not changed)."""
    if now <= 0.0:
        return 0.0 if before <= 0.0 else float("inf")
    return abs(now - before) / now


class EarlyStop:
    """The stop as a step hook (module docstring).

    Args:
        run: the ``generation.Generation`` (its ``schedule`` and ``steps``; it gets
            ``stop_reason`` when the hook stops it). config: the criterion. enabled: False
            measures and logs the change without stopping (for tuning the criterion).
    """

    name = "early_stop"

    def __init__(self, run, config: StopConfig, enabled: bool = True) -> None:
        self.run, self.config, self.enabled = run, config, enabled
        self.history: dict[int, float] = {}  # check step -> occupied fraction, last window only
        self.calm = 0

    def after_step(self, step: int, record: dict) -> bool:
        """Check after ``step`` steps when one is due; the change goes into ``record``."""
        cfg = self.config
        if step % cfg.every:
            return False
        self.history[step] = float(record[SIGNAL])
        before = self.history.get(step - cfg.window)
        if before is not None:
            change = relative_change(self.history[step], before)
            record["occupied_change"] = change
            self.calm = self.calm + 1 if change < cfg.tolerance else 0
        self.history = {s: v for s, v in self.history.items() if s > step - cfg.window}
        if self.enabled and self._done(step):
            self.run.stop_reason = (
                f"converged: the field's occupied fraction changed by less than "
                f"{cfg.tolerance:g} over {cfg.window} steps at {self.calm} checks in a row"
            )
        return True

    def _done(self, step: int) -> bool:
        run, cfg = self.run, self.config
        if self.calm < cfg.patience or step < cfg.min_fraction * run.steps:
            return False
        return run.schedule.finished(step, run.steps)

    def state_dict(self) -> dict:
        return {"history": dict(self.history), "calm": self.calm}

    def load_state_dict(self, state: dict) -> None:
        self.history = {int(s): float(v) for s, v in state.get("history", {}).items()}
        self.calm = int(state["calm"])
