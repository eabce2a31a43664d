"""The per-request planning options (:class:`PlanOptions`), in a module of their own: a
process that only hands courses to planning workers (``layla plan`` with a worker pool) makes
them without importing the planner and SciPy (:mod:`layla_planner.planner` imports the class
from here)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .cell import CellConfig


@dataclass(frozen=True)
class PlanOptions:
    """Per-request planning options (defaults come from the cell)."""

    speed: float | None = None
    """Requested laydown speed, m/s (None → cell default)."""
    exact: bool = False
    """Interpolate the waypoints as given instead of smoothing them."""
    dt: float | None = None
    """Sample step, s (None → the cell's RSI cycle, ``rsi.cycle_ms``)."""
    reverse: bool = False
    """Lay the course in the opposite direction."""
    max_deviation: float | None = None
    """Accept a smooth fit deviating up to this from the waypoints, m (None → cell setting)."""
    repair: bool = False
    """Apply the certain repairs of export defects (:mod:`.defects`) instead of refusing the course."""

    def sample_step(self, cell: CellConfig) -> float:
        """The sample step (s): ``dt``, else the cell's RSI cycle."""
        return self.dt if self.dt is not None else cell.rsi.cycle_ms / 1000.0
