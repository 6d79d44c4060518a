"""An Instant-NGP style occupancy grid: a per-cell density EMA, a binary mask, ray marching.

The grid never knows what the field is: updates take ``sigma_fn(points [M, 3]) -> sigma [M]``
(world coordinates, evaluated under ``torch.no_grad``), as nerfacc's samplers do.

Update rule (``update_cells``), the max-EMA of Instant-NGP / nerfacc: for every chosen cell, the
field is evaluated at one uniformly jittered point inside it and ``density = max(density *
decay, sigma)``. Only the chosen cells change (nerfacc's variant; Instant-NGP also decays the
unchosen cells). Then a cell is occupied iff ``density > min(mean density, occ_threshold /
step_size)``: its opacity over one step, ``sigma * step_size``, exceeds ``occ_threshold``, or its
density exceeds the grid's mean.

Empty-mask fallback: if no cell passes the threshold (e.g. a field that is zero everywhere,
or one collapsed early in training), the mask is set to ALL cells occupied, so rays keep
sampling everywhere and the field can regrow; ``n_fallbacks`` counts these updates.

Cell choice (``choose_cells``): at training steps ``< warmup_steps`` all cells (counted in
training steps, as Instant-NGP and nerfacc do: with ``evaluate_every = 1`` these are the first
``warmup_steps`` updates, with the default 16 the first 16); afterwards R^3/4 cells drawn
uniformly plus R^3/4 drawn from the occupied cells (with replacement), deduplicated into a
sorted list of distinct cells, so the EMA kernel never writes a cell twice. All randomness
comes from the caller's ``torch.Generator``.

The field's own occupied share (``field_fraction``): the max-EMA lets a cell the field has
emptied stay occupied for many updates (a chosen cell loses 5 % of its density per update), so
the mask trails a shrinking field. An update therefore also estimates what the field occupies
now, from the fresh densities it evaluates anyway: per stratum of the mask before the update
(occupied cells, empty cells), the share of its evaluated cells whose density passes the same
threshold, weighted by the stratum's size. Within a stratum every cell is equally likely to be
chosen, so each share is unbiased; the occupied stratum is sampled densely (the second draw),
which makes the estimate about ten times less noisy than the uniform draw's alone
(docs/results.md, "The early stop").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from warpnerf import _checks
from warpnerf.ops import marching


class OccupancyGrid(nn.Module):
    """R^3 occupancy grid over a box, with an EMA of densities and a uint8 mask [R, R, R].

    Buffers (saved in ``state_dict``): ``aabb`` [6], ``density`` [R^3] float32, ``mask``
    [R, R, R] uint8 (1 = occupied; all ones before the first update), ``n_updates`` and
    ``n_fallbacks`` (int64 scalars).

    Args:
        resolution: R >= 1 cells per axis (at most 1024).
        aabb: the box (x0, y0, z0, x1, y1, z1).
        decay: EMA decay in [0, 1].
        occ_threshold: opacity over one step above which a cell is occupied (>= 0).
        warmup_steps: training steps (>= 0) during which every update touches all cells.
        evaluate_every: ``update(step, ...)`` updates when ``step % evaluate_every == 0`` (>= 1).
    """

    def __init__(
        self,
        resolution: int = 64,
        aabb: Sequence[float] = marching.DEFAULT_AABB,
        *,
        decay: float = 0.95,
        occ_threshold: float = 0.01,
        warmup_steps: int = 256,
        evaluate_every: int = 16,
    ) -> None:
        super().__init__()
        res = _checks.check_int("resolution", resolution, low=1, high=1024)
        self.decay = _checks.check_float("decay", decay, low=0.0, high=1.0)
        self.occ_threshold = _checks.check_float("occ_threshold", occ_threshold, low=0.0)
        self.warmup_steps = _checks.check_int("warmup_steps", warmup_steps, low=0)
        self.evaluate_every = _checks.check_int("evaluate_every", evaluate_every, low=1)
        box = marching.parse_aabb(aabb)
        self.register_buffer("aabb", torch.tensor(box, dtype=torch.float32))
        self.register_buffer("density", torch.zeros(res**3, dtype=torch.float32))
        self.register_buffer("mask", torch.ones(res, res, res, dtype=torch.uint8))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.int64))
        self.register_buffer("n_fallbacks", torch.zeros((), dtype=torch.int64))
        # not a buffer, so checkpoints keep their keys; None until an update has measured it
        self._field_fraction: float | None = None

    @property
    def resolution(self) -> int:
        """Cells per axis."""
        return self.mask.shape[0]

    @property
    def occupied_fraction(self) -> float:
        """Fraction of cells marked occupied."""
        return float(self.mask.float().mean())

    @property
    def field_fraction(self) -> float:
        """The share of cells the field occupied at the last update, estimated from the fresh
        densities of its cells (module docstring); the mask's share before any update."""
        if self._field_fraction is None:
            return self.occupied_fraction
        return self._field_fraction

    def choose_cells(self, step: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The distinct, sorted flat cells [M] int32 an update at ``step`` evaluates."""
        _checks.check_int("step", step, low=0)
        n, device = self.density.shape[0], self.density.device
        if step < self.warmup_steps:
            return torch.arange(n, dtype=torch.int32, device=device)
        quarter = max(n // 4, 1)
        uniform = torch.randint(n, (quarter,), generator=generator, device=device)
        occupied = torch.nonzero(self.mask.view(-1)).view(-1)
        chosen = torch.zeros(n, dtype=torch.bool, device=device)
        chosen[uniform] = True
        if occupied.numel():  # never empty after an update (fallback), but a loaded mask may be
            picks = torch.randint(occupied.shape[0], (quarter,), generator=generator, device=device)
            chosen[occupied[picks]] = True
        return torch.nonzero(chosen).view(-1).to(torch.int32)

    @torch.no_grad()
    def update_cells(
        self,
        cells: torch.Tensor,
        jitter: torch.Tensor,
        sigma_fn: Callable[[torch.Tensor], torch.Tensor],
        step_size: float,
    ) -> None:
        """The deterministic part of an update: EMA at ``cells`` (jittered), then the mask.

        Args:
            cells: [M] int32 strictly increasing flat cell indices.
            jitter: [M, 3] float32 in [0, 1): the evaluation point inside each cell.
            sigma_fn: the field's density at world points, [M, 3] -> [M] (or [M, 1]).
            step_size: the marching step the threshold refers to (> 0).
        """
        step_size = _checks.check_float("step_size", step_size, positive=True)
        if not callable(sigma_fn):
            raise TypeError(f"sigma_fn must be callable, got {type(sigma_fn).__name__}")
        res = self.resolution
        points = marching.occupancy_cell_points(cells, jitter, self.aabb, res)
        sigma = sigma_fn(points)
        _checks.check_tensor("sigma_fn(points)", sigma, device=points.device, finite=True)
        if sigma.numel() != cells.shape[0] or sigma.dim() > 2:
            raise ValueError(f"sigma_fn must return [M] or [M, 1] for M = {cells.shape[0]}")
        sigma = sigma.reshape(-1).to(torch.float32).contiguous()
        marching.occupancy_ema_update_(self.density, cells, sigma, self.decay)
        thresh = min(float(self.density.mean()), self.occ_threshold / step_size)
        self._field_fraction = self._stratified_share(cells, sigma > thresh)
        mask = marching.occupancy_binarize(self.density, thresh).view(res, res, res)
        if not bool(mask.any()):
            mask.fill_(1)
            self.n_fallbacks += 1
        self.mask.copy_(mask)
        self.n_updates += 1

    def _stratified_share(self, cells: torch.Tensor, fresh: torch.Tensor) -> float:
        """The field's occupied share from ``fresh`` [M] (cell ``cells[i]`` passes the
        threshold), per stratum of the current mask (module docstring)."""
        before = self.mask.view(-1).bool()
        sampled, occupied = before[cells.long()], int(before.sum())
        share = 0.0
        for stratum, size in ((True, occupied), (False, before.numel() - occupied)):
            hits = fresh[sampled == stratum]
            if size and hits.numel():
                share += size * float(hits.float().mean())
        return share / before.numel()

    def update(
        self,
        step: int,
        sigma_fn: Callable[[torch.Tensor], torch.Tensor],
        step_size: float,
        generator: torch.Generator | None = None,
    ) -> bool:
        """Update the grid if ``step % evaluate_every == 0``; returns whether it did.

        Draws the cells (``choose_cells``) and then the jitter [M, 3] from ``generator``.
        """
        _checks.check_int("step", step, low=0)
        _checks.check_float("step_size", step_size, positive=True)
        if not callable(sigma_fn):
            raise TypeError(f"sigma_fn must be callable, got {type(sigma_fn).__name__}")
        if step % self.evaluate_every:
            return False
        cells = self.choose_cells(step, generator)
        jitter = torch.rand(cells.shape[0], 3, generator=generator, device=self.density.device)
        self.update_cells(cells, jitter, sigma_fn, step_size)
        return True

    def param_groups(self, lr: float) -> list[dict]:
        """None: the grid has no trainable parameters (the ``Sampler`` protocol)."""
        return []

    def render_losses(self, weights: torch.Tensor) -> dict[str, torch.Tensor]:
        """None: the grid adds no loss to a render (the ``Sampler`` protocol)."""
        return {}

    def march(
        self, origins: torch.Tensor, directions: torch.Tensor, step_size: float, **kwargs
    ) -> marching.PackedSamples:
        """``marching.march_rays`` through this grid's mask and box (not differentiable)."""
        return marching.march_rays(
            origins, directions, self.mask, self.aabb.tolist(), step_size, **kwargs
        )
