"""A Nerfacto-style proposal sampler: small density hash grids propose where the field samples.

A drop-in replacement for ``warpnerf.occupancy_grid.OccupancyGrid`` in the renderer: the same
``march``/``update``/``occupied_fraction`` interface and the packed layout of DESIGN.md.

Sampling (``ProposalSampler.march``), per ray:

1. Ray-box intersection: a ray is sampled only inside ``aabb`` (clamped to [near, far]); rays
   that miss it get zero samples. Proposal level 0 starts from ``num_proposal_samples[0]``
   intervals uniform in t between entry and exit: in a bounded box uniform spacing is the right
   prior (nerfacto's piecewise linear-disparity spacing is for unbounded scenes).
2. For each level l, the proposal network l (a 5-level hash grid, a tiny MLP, the field's
   Magic3D blob and softplus, so proposals start from the same ball as the field) gives a
   density at the interval midpoints; the intervals' compositing weights (torch, with grad) make
   a histogram, and ``num_proposal_samples[l + 1]`` + 1 new edges (or ``num_field_samples`` + 1
   after the last level) are drawn from it by inverse CDF (``warpnerf.ops.proposal``, a Warp
   kernel): stratified with jitter from the generator in ``train()`` mode with grad enabled (a
   training step), the strata's midpoints otherwise (``eval()`` mode, or any render under
   ``torch.no_grad``: evaluation, export and viewer renders are deterministic and never draw
   from the run's generator). Each bin gets ``histogram_padding`` extra mass so the samples
   never leave a region entirely. Before drawing, the weights are raised to nerfacto's
   annealing exponent ``a(s) = k f / ((k - 1) f + 1)``, ``f = min(s / anneal_steps, 1)``,
   ``k = anneal_slope``, s the step of the last ``update``: uniform sampling at step 0
   (a = 0), the proposals from ``anneal_steps`` on (a = 1).
3. The last edges are the field's samples: ``min(num_field_samples, max_samples)`` contiguous
   intervals per hitting ray, returned packed. ``step_size`` is ignored (the sample budget is
   fixed per ray, not per unit length).

Losses: with torch grad enabled, ``march`` stores on the sampler each level's edges and weights
(with grad through its proposal network) and the final edges. ``interlevel_loss(weights)`` and
``distortion_loss(weights)`` refer to the LAST march made with grad enabled (a march under
``torch.no_grad`` leaves them alone), ``weights`` being the field's compositing weights of
that march's samples [S]. The interlevel loss (Mip-NeRF 360, ``warpnerf.ops.proposal``) is summed
over the proposal levels and trains only the proposal networks (it detaches ``weights``); it
averages over the rays that hit the box.

Why (64, 32) proposal samples and 32 field samples by default, not nerfacto's (256, 96) and 48:
on 2 CPU cores every point costs a hash-grid lookup and its backward. The occupancy-grid path
puts ~40 field samples on a ray through the default blob (step 2 sqrt(3) / 192), so 32 field
samples keep the field's cost per ray at or below it; unlike the grid, though, the proposals
sample EVERY ray that hits the box, empty or not. Measured on 2048 rays (2 training cameras,
32x32; torch on one thread, a busy 2-core machine, best of 15): the default march 35-46 ms
without grad and 83 ms with grad plus the interlevel loss's backward, vs 5 ms for
``OccupancyGrid.march`` (64^3, the initial blob: 717 rays, 28k samples); field forward +
backward on the samples, march included, 116 ms on the proposals' 65k samples vs 37 ms on the
grid's. Nerfacto's (256, 96) + 48 costs 160 ms (march, no grad) and 330 ms (with grad and
backward). A 32x32 or 64x64 generated object has no detail that needs 256 proposal bins.

``update`` needs no field update (the proposals learn from the interlevel loss), but keeps a
cheap ``occupied_fraction``: every ``evaluate_every`` steps, the fraction of the cells of an
``occupancy_resolution``^3 lattice whose centre has ``sigma * step_size > occ_threshold``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

from warpnerf import _checks
from warpnerf.field import density_blob
from warpnerf.ops import marching
from warpnerf.ops import proposal as ops
from warpnerf.ops.hash_encoding import HashEncoding, HashGridConfig
from warpnerf.precision import autocast_bf16


def _small_grid(max_resolution: int) -> HashGridConfig:
    return HashGridConfig(
        num_levels=5,
        features_per_level=2,
        log2_hashmap_size=14,
        base_resolution=16,
        max_resolution=max_resolution,
    )


@dataclass(frozen=True)
class ProposalConfig:
    """Hyper-parameters of ``ProposalSampler`` (validated on construction)."""

    num_proposal_samples: tuple[int, ...] = (64, 32)
    """Intervals per ray at each proposal level (nerfacto: (256, 96); module docstring)."""
    num_field_samples: int = 32
    """Intervals per ray given to the field (nerfacto: 48), capped by ``march``'s max_samples."""
    encodings: tuple[HashGridConfig, ...] = field(
        default_factory=lambda: (_small_grid(128), _small_grid(256))
    )
    """The hash grid of each proposal network (one per level; nerfacto: 5 levels, 16 -> 128
    then 16 -> 256)."""
    hidden: int = 16
    """Width of each proposal MLP's one hidden layer (0: a linear map to the density)."""
    blob_density: float = 10.0
    """The field's Magic3D blob offset at the centre (0: no blob)."""
    blob_radius: float = 0.5
    """Radius where the blob's offset crosses zero, world units (> 0)."""
    histogram_padding: float = 0.01
    """Mass added to every bin before drawing (>= 0; nerfacto's 0.01)."""
    anneal_slope: float = 10.0
    """k of the annealing exponent (>= 1; nerfacto's proposal_weights_anneal_slope)."""
    anneal_steps: int = 100
    """Steps until the exponent reaches 1 (0: no annealing; nerfacto: 1000 of 30000 steps)."""
    near: float = 0.0
    """Lower clamp of t (>= 0)."""
    far: float | None = None
    """Upper clamp of t (> near), or None: the box alone bounds the ray."""
    aabb: tuple[float, ...] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    """The scene box: samples lie inside it; mapped to the encodings' unit cube."""
    bf16: bool = False
    """Run the proposal MLPs under bfloat16 autocast where the CPU has bfloat16 units (16 wide:
    it buys nothing)."""
    occupancy_resolution: int = 32
    """Cells per axis of the lattice ``occupied_fraction`` is measured on."""
    occ_threshold: float = 0.01
    """Opacity over one step above which a lattice cell counts as occupied."""
    evaluate_every: int = 16
    """``update`` measures ``occupied_fraction`` when ``step % evaluate_every == 0``."""
    empty_opacity: float = 0.0
    """Training marches give no field samples to rays whose last proposal level composites to
    an opacity below this (0: every ray that hits the box gets them); renders sample all."""
    full_every: int = 16
    """With ``empty_opacity``, the training marches of steps ``step % full_every == 0`` sample
    every ray, so the proposals learn density that grows where they saw none."""

    def __post_init__(self) -> None:
        levels = self.num_proposal_samples
        if not isinstance(levels, tuple) or not levels:
            raise ValueError(f"num_proposal_samples must be a non-empty tuple, got {levels!r}")
        for i, n in enumerate(levels):
            _checks.check_int(f"num_proposal_samples[{i}]", n, low=1, high=4096)
        _checks.check_int("num_field_samples", self.num_field_samples, low=1, high=4096)
        if not isinstance(self.encodings, tuple) or len(self.encodings) != len(levels):
            raise ValueError(
                f"encodings must be a tuple of {len(levels)} HashGridConfig (one per proposal "
                f"level), got {self.encodings!r}"
            )
        for i, enc in enumerate(self.encodings):
            if not isinstance(enc, HashGridConfig):
                raise TypeError(f"encodings[{i}] must be a HashGridConfig, got {type(enc)}")
        _checks.check_int("hidden", self.hidden, low=0, high=1024)
        _checks.check_float("blob_density", self.blob_density, low=0.0)
        _checks.check_float("blob_radius", self.blob_radius, positive=True)
        _checks.check_float("histogram_padding", self.histogram_padding, low=0.0)
        _checks.check_float("anneal_slope", self.anneal_slope, low=1.0)
        _checks.check_int("anneal_steps", self.anneal_steps, low=0)
        marching._near_far(self.near, self.far)
        marching.parse_aabb(self.aabb)
        if not isinstance(self.bf16, bool):
            raise TypeError(f"bf16 must be a bool, got {type(self.bf16).__name__}")
        _checks.check_int("occupancy_resolution", self.occupancy_resolution, low=1, high=256)
        _checks.check_float("occ_threshold", self.occ_threshold, low=0.0)
        _checks.check_int("evaluate_every", self.evaluate_every, low=1)
        _checks.check_float("empty_opacity", self.empty_opacity, low=0.0, high=1.0)
        _checks.check_int("full_every", self.full_every, low=1)


class ProposalNetwork(nn.Module):
    """Density only: hash grid + tiny MLP (or linear) + the Magic3D blob, softplus.

    Args:
        encoding: the hash grid's configuration.
        config: the sampler's configuration (MLP width, blob, box, bf16).
        generator: randomness of the table's and the MLP's initialisation.
    """

    def __init__(self, encoding: HashGridConfig, config: ProposalConfig, generator=None):
        super().__init__()
        self.config = config
        self.encoding = HashEncoding(encoding, generator)
        dim = encoding.output_dim
        if config.hidden:
            self.mlp = nn.Sequential(
                nn.Linear(dim, config.hidden), nn.ReLU(), nn.Linear(config.hidden, 1)
            )
        else:
            self.mlp = nn.Sequential(nn.Linear(dim, 1))
        for layer in self.mlp:  # torch's default init, but drawn from ``generator``
            if isinstance(layer, nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                nn.init.uniform_(layer.weight, -bound, bound, generator=generator)
                nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
        box = torch.tensor(config.aabb, dtype=torch.float32)
        self.register_buffer("box_min", box[:3].clone(), persistent=False)
        self.register_buffer("box_size", (box[3:] - box[:3]).clone(), persistent=False)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """World points [M, 3] float32 -> density [M] >= 0."""
        unit = ((points - self.box_min) / self.box_size).contiguous()
        features = self.encoding(unit)
        with autocast_bf16(self.config.bf16, features.device):
            raw = self.mlp(features).float()[:, 0]
        cfg = self.config
        if cfg.blob_density:
            raw = raw + density_blob(points, cfg.blob_density, cfg.blob_radius)
        return nn.functional.softplus(raw)


def interval_weights(sigma: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Compositing weights [R, N] of densities [R, N] on contiguous intervals (edges [R, N + 1]),
    no early stop; differentiable in ``sigma``."""
    tau = sigma * (edges[:, 1:] - edges[:, :-1])
    before = torch.cat([tau.new_zeros(tau.shape[0], 1), torch.cumsum(tau, 1)[:, :-1]], 1)
    return torch.exp(-before) * (1.0 - torch.exp(-tau))


class ProposalSampler(nn.Module):
    """Proposal networks sampling rays level by level (module docstring).

    Buffers (saved in ``state_dict`` with the networks' parameters): ``step`` (int64, the step
    of the last ``update``, which the annealing reads), ``occupied`` (float32, the last measured
    occupied fraction; 1 before the first measurement) and ``n_updates`` (int64).

    Args:
        config: the sampler's hyper-parameters.
        generator: randomness of the networks' initialisation (tables and MLPs: a sampler is
            reproducible from it alone), and of the stratified jitter of any ``march`` not
            given its own generator (None: torch's global generator).
    """

    def __init__(self, config: ProposalConfig | None = None, generator=None) -> None:
        super().__init__()
        self.config = config if config is not None else ProposalConfig()
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator)}")
        self.generator = generator
        self.networks = nn.ModuleList(
            ProposalNetwork(enc, self.config, generator) for enc in self.config.encodings
        )
        self.register_buffer("step", torch.zeros((), dtype=torch.int64))
        self.register_buffer("occupied", torch.ones((), dtype=torch.float32))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.int64))
        self._last: dict | None = None

    # ------------------------------------------------------------------ properties

    @property
    def occupied_fraction(self) -> float:
        """Fraction of lattice cells measured occupied by the last ``update`` (1 before any)."""
        return float(self.occupied)

    @property
    def field_fraction(self) -> float:
        """``occupied_fraction``: the lattice is measured fresh at every update."""
        return self.occupied_fraction

    @property
    def anneal_exponent(self) -> float:
        """The exponent the proposal weights are raised to before drawing (module docstring)."""
        cfg = self.config
        if cfg.anneal_steps == 0:
            return 1.0
        f = min(int(self.step) / cfg.anneal_steps, 1.0)
        k = cfg.anneal_slope
        return k * f / ((k - 1.0) * f + 1.0)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def param_groups(self, lr: float) -> list[dict]:
        """Adam groups: the hash tables and the MLPs, both at ``lr``."""
        lr = _checks.check_float("lr", lr, positive=True)
        tables = [net.encoding.table for net in self.networks]
        mlps = [p for net in self.networks for p in net.mlp.parameters()]
        return [{"params": tables, "lr": lr}, {"params": mlps, "lr": lr}]

    # ------------------------------------------------------------------ sampling

    def march(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        step_size: float | None = None,
        *,
        max_samples: int = 1024,
        generator: torch.Generator | None = None,
    ) -> marching.PackedSamples:
        """Sample rays through the proposal levels into packed samples (module docstring).

        Args:
            origins: [R, 3] float32 ray origins.
            directions: [R, 3] float32 directions (any nonzero length; t is in their units).
            step_size: ignored (the interface of ``OccupancyGrid.march``); None or > 0.
            max_samples: >= 1, caps the field samples per ray.
            generator: the jitter's randomness in train mode (default: the constructor's).

        Returns:
            PackedSamples (float32): ``min(num_field_samples, max_samples)`` contiguous,
            sorted intervals per ray that hits the box, none for the others. The positions are
            not differentiable.
        """
        _checks.check_tensor("origins", origins, shape=[None, 3], dtypes=[torch.float32])
        n_rays = origins.shape[0]
        _checks.check_tensor("directions", directions, shape=[n_rays, 3], dtypes=[torch.float32])
        _checks.check_tensor("origins", origins, finite=True)
        _checks.check_tensor("directions", directions, device=origins.device, finite=True)
        if n_rays and bool((directions.abs().amax(1) == 0).any()):
            raise ValueError("directions must be nonzero vectors")
        if step_size is not None:
            _checks.check_float("step_size", step_size, positive=True)
        n_field = min(
            self.config.num_field_samples, _checks.check_int("max_samples", max_samples, low=1)
        )
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator)}")
        gen = generator if generator is not None else self.generator
        cfg = self.config
        t_near, t_far, hit = marching.ray_aabb_intersect(
            origins, directions, cfg.aabb, cfg.near, cfg.far
        )
        rays = torch.nonzero(hit).squeeze(1)
        o, d = origins[rays], directions[rays]
        n0 = cfg.num_proposal_samples[0]
        frac = torch.arange(n0 + 1, dtype=torch.float32, device=origins.device) / n0
        lo, hi = t_near[rays, None], t_far[rays, None]
        edges = torch.cat([(lo + frac[:-1] * (hi - lo)), hi], 1)
        store = torch.is_grad_enabled()
        if rays.numel() == 0:
            edges = origins.new_zeros(0, n_field + 1)
            if store:
                self._last = {"levels": [], "edges": edges}
            return self._pack(rays, edges, n_rays)
        counts = cfg.num_proposal_samples[1:] + (n_field,)
        levels = []
        exponent = self.anneal_exponent
        for net, n_next in zip(self.networks, counts, strict=True):
            mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
            points = (o[:, None, :] + d[:, None, :] * mid[..., None]).reshape(-1, 3)
            weights = interval_weights(net(points).view(mid.shape), edges)
            if store:
                levels.append((edges, weights))
            edges = self._resample(edges, weights.detach(), n_next + 1, exponent, gen)
        keep = self._kept_rays(weights.detach())
        if store:
            self._last = {"levels": levels, "edges": edges, "keep": keep}
        if keep is None:
            return self._pack(rays, edges, n_rays)
        return self._pack(rays[keep], edges[keep], n_rays)

    def _kept_rays(self, weights: torch.Tensor) -> torch.Tensor | None:
        """Indices of the rays (of those hitting the box) that get field samples, or None for
        all: ``empty_opacity`` culls on training marches but every ``full_every``-th step."""
        cfg = self.config
        training = self.training and torch.is_grad_enabled()
        if not cfg.empty_opacity or not training or int(self.step) % cfg.full_every == 0:
            return None
        return torch.nonzero(weights.sum(1) >= cfg.empty_opacity).squeeze(1)

    def _resample(self, edges, weights, num_edges, exponent, gen) -> torch.Tensor:
        """[H, K] new edges from the bins ``edges`` [H, N + 1] weighted by ``weights`` [H, N]."""
        h, n = weights.shape
        if exponent != 1.0:
            weights = weights.clamp_min(0.0) ** exponent
        counts = torch.full((h,), n, dtype=torch.int32, device=edges.device)
        info = torch.stack([torch.arange(h, dtype=torch.int32, device=edges.device) * n, counts], 1)
        jitter = None
        if self.training and torch.is_grad_enabled():  # renders (no_grad) draw nothing
            jitter = torch.rand(h * num_edges, generator=gen, device=edges.device)
        new, _ = ops.resample_intervals(
            edges[:, :-1].reshape(-1),
            edges[:, 1:].reshape(-1),
            weights.reshape(-1).contiguous(),
            info,
            num_edges,
            padding=self.config.histogram_padding,
            jitter=jitter,
        )
        return new.view(h, num_edges)

    @staticmethod
    def _pack(rays: torch.Tensor, edges: torch.Tensor, n_rays: int) -> marching.PackedSamples:
        k = edges.shape[1] - 1
        counts = torch.zeros(n_rays, dtype=torch.int32, device=edges.device)
        counts[rays] = k
        offsets = torch.cumsum(counts, 0, dtype=torch.int32) - counts
        ray_indices = rays.to(torch.int32).repeat_interleave(k)
        t_starts = edges[:, :-1].reshape(-1).contiguous()
        t_ends = edges[:, 1:].reshape(-1).contiguous()
        return marching.PackedSamples(
            ray_indices, t_starts, t_ends, torch.stack([offsets, counts], 1)
        )

    # ------------------------------------------------------------------ losses

    def _final(self, weights: torch.Tensor) -> tuple[dict, torch.Tensor]:
        if self._last is None:
            raise RuntimeError("no march with grad enabled yet: the losses refer to the last one")
        edges, keep = self._last["edges"], self._last.get("keep")
        h, k = edges.shape[0], edges.shape[1] - 1
        shape = [(h if keep is None else keep.numel()) * k]
        _checks.check_tensor("weights", weights, shape=shape, dtypes=[torch.float32])
        if keep is None:
            return self._last, weights.view(h, k)
        # Culled rays' field weights are zero: the field is transparent where it is not sampled.
        return self._last, weights.new_zeros(h, k).index_copy(0, keep, weights.view(-1, k))

    def interlevel_loss(self, weights: torch.Tensor) -> torch.Tensor:
        """Mip-NeRF 360's interlevel loss, summed over proposal levels (scalar, module docstring).

        Args:
            weights: [S] the field's compositing weights of the last march's samples (detached
                here: the loss trains only the proposal networks).
        """
        last, target = self._final(weights)
        target = target.detach()
        loss = target.new_zeros(())
        for env_edges, env_weights in last["levels"]:
            loss = loss + ops.interlevel_loss(last["edges"], target, env_edges, env_weights)
        return loss

    def render_losses(self, weights: torch.Tensor) -> dict[str, torch.Tensor]:
        """The ``Sampler`` protocol's losses of the last march: ``interlevel`` (trains the
        proposal networks only) and ``distortion`` (the field's weights, with grad)."""
        return {
            "interlevel": self.interlevel_loss(weights.detach()),
            "distortion": self.distortion_loss(weights),
        }

    def distortion_loss(self, weights: torch.Tensor) -> torch.Tensor:
        """Mip-NeRF 360's distortion loss over the last march's samples (scalar, world t).

        Args:
            weights: [S] the field's compositing weights of those samples (with grad).
        """
        last, w = self._final(weights)
        return ops.distortion_loss(last["edges"], w)

    # ------------------------------------------------------------------ update

    @torch.no_grad()
    def update(
        self,
        step: int,
        sigma_fn: Callable[[torch.Tensor], torch.Tensor],
        step_size: float,
        generator: torch.Generator | None = None,
    ) -> bool:
        """Record ``step`` (annealing); measure ``occupied_fraction`` if ``step % evaluate_every
        == 0`` (at the lattice's cell centres: ``generator`` is unused). Returns whether it did."""
        _checks.check_int("step", step, low=0)
        step_size = _checks.check_float("step_size", step_size, positive=True)
        if not callable(sigma_fn):
            raise TypeError(f"sigma_fn must be callable, got {type(sigma_fn).__name__}")
        self.step.fill_(step)
        cfg = self.config
        if step % cfg.evaluate_every:
            return False
        points = self.cell_centres()
        sigma = sigma_fn(points)
        _checks.check_tensor("sigma_fn(points)", sigma, device=points.device, finite=True)
        if sigma.numel() != points.shape[0] or sigma.dim() > 2:
            raise ValueError(f"sigma_fn must return [M] or [M, 1] for M = {points.shape[0]}")
        opacity = sigma.reshape(-1).float() * step_size
        self.occupied.fill_(float((opacity > cfg.occ_threshold).float().mean()))
        self.n_updates += 1
        return True

    def cell_centres(self) -> torch.Tensor:
        """[R^3, 3] float32 world centres of the ``occupancy_resolution``^3 lattice's cells."""
        res = self.config.occupancy_resolution
        box = self.occupied.new_tensor(self.config.aabb)
        axis = (torch.arange(res, dtype=torch.float32, device=box.device) + 0.5) / res
        grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        return box[:3] + grid * (box[3:] - box[:3])
