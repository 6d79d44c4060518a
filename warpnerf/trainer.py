"""Score-distillation training of one prompt: the run, its steps, its checkpoint, its resume.

A run is a folder (DESIGN.md): ``config.json`` (a ``GenerateConfig``, everything that makes the
run), ``checkpoint.pt`` (field, occupancy grid, optimizer, the run's random generator, step;
written atomically every ``checkpoint_every`` steps and at the end), ``metrics.jsonl`` (one line
per logged step). All randomness of a step (cameras, shading, light, t, noise, grid jitter) comes
from the one ``torch.Generator`` saved in the checkpoint, and every kernel is deterministic, so
a run resumed from its checkpoint continues exactly as the uninterrupted run would.

One step: B cameras from the benchmark's training distribution, a shading (``methods``), the
method's latents (DreamFusion: render RGB + VAE encode; Latent-NeRF: render latents), t from
``[t_min, t_max(step)]``, the SDS gradient with classifier-free guidance, the detached-target
loss (divided by B) plus the regularisers, one Adam step, and an occupancy-grid update.
Regularisers (weights in the config, 0 = off): ``opacity`` DreamFusion's sparsity
``mean(sqrt(opacity^2 + 0.01))``, ``entropy`` the binary entropy of the per-ray opacity (pushes
rays to empty or solid, against density haze), ``orientation`` DreamFusion's penalty on normals
that face away from the camera (shaded steps only).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, replace
from dataclasses import field as dc_field
from pathlib import Path

import torch

from warpnerf import _checks, methods, sds
from warpnerf.cameras import TRAINING_RANGES, CameraRanges, sample_training_cameras
from warpnerf.field import FieldConfig, NeRFField
from warpnerf.occupancy_grid import OccupancyGrid
from warpnerf.renderer import RenderConfig
from warpnerf.size_hold import SizeHold, SizeHoldConfig, prior_area, render_area

#: Steps per method when not given. Latent-NeRF's objects keep growing over a run (docs/results.md,
#: section 6): the cube and cylinder peak at 150-250 steps, the cone and castle need 800. Over the
#: ten prompts 800 steps gave mean IoU 0.803 with every prompt >= 0.7, against 0.788 at 400 (castle
#: 0.651), at the price of the cube (0.776 against 0.881). Since the size hold stops the growth
#: (``warpnerf.size_hold``), the cone's tip wants 1200: 0.894 / 0.894 / 0.901 over seeds 0-2 at
#: step 1200 against 0.838 / 0.870 / 0.857 at 800, unheld (docs/results.md, section 12).
#: DreamFusion's banana, measured along one run, went 0.685 at 800 steps, 0.717 at 1200 and 0.709
#: at 1600: 1200.
DEFAULT_STEPS = {"dreamfusion": 1200, "latent-nerf": 1200}

#: The NeRF representations (``GenerateConfig.backend``): hash grid + occupancy grid (Instant-NGP),
#: hash grid + proposal sampling (Nerfacto), vector-matrix factors + occupancy grid (TensoRF).
BACKENDS = ("ngp", "nerfacto", "tensorf")
#: The default representation: TensoRF 4/12 beat the hash grid on the ten catalogue prompts with
#: both methods at a fraction of the step time (docs/results.md).
DEFAULT_BACKEND = "tensorf"
#: Each method's TensoRF options where they differ from ``TensoRFConfig``'s (used when a config
#: names no ``tensorf``). DreamFusion's blob falls at 0.4 of its slope beyond the radius: the
#: cone's base at |x| = 1 then costs -4 on the pre-activation, not -10, and the cone reached
#: IoU 0.848 / 0.892 (seeds 0 / 1) against 0.775 / 0.767, the other primitives within 0.01.
#: Latent-NeRF keeps the linear blob: without its steep outer part the latent head grows past
#: the cube (0.723 against 0.881) and the cylinder (docs/results.md, section 6).
METHOD_TENSORF = {"dreamfusion": {"blob_outer_slope": 0.4}, "latent-nerf": {}}
#: Optimisation defaults (``GenerateConfig.lr`` and ``lambda_entropy`` when not given) per
#: (backend, method); every pair not listed gets ``BASE_OPTIM``. DreamFusion on TensoRF trains its
#: factors at 0.02 with entropy 100, which raises the thin banana's densities (99.9th percentile
#: 14.6 against 6.6). Paired with 0.01 / 0.01 over the ten prompts at seed 0: mean IoU 0.873
#: against 0.854 on the session-7 prior (banana 0.830 against 0.734, castle 0.926 against 0.848,
#: cone 0.896 against 0.928), 0.846 against 0.835 on the one before (docs/results.md, section 8).
BASE_OPTIM = {"lr": 1e-2, "lambda_entropy": 1e-2}
METHOD_OPTIM = {("tensorf", "dreamfusion"): {"lr": 2e-2, "lambda_entropy": 100.0}}
#: Perp-Neg weight per method (``GenerateConfig.perp_neg`` when not given). DreamFusion at 1 over
#: the ten prompts (seed 0): mean IoU 0.881 against 0.873, the blue jay 0.789 against 0.713 with
#: its back views now twice as close to the true back as to the true front (Janus 0.67 -> 0),
#: at 1.05x the step (docs/results.md, section 9). Latent-NeRF keeps 0 (not measured with it).
METHOD_PERP_NEG = {"dreamfusion": 1.0, "latent-nerf": 0.0}
#: Guidance scale per method (``GenerateConfig.guidance_scale`` when not given; the probe: 10
#: beat 30). Latent-NeRF's objects grow less at lower guidance: over white at seed 0, the torus
#: 0.758 / 0.801 / 0.834 and the cylinder 0.833 / 0.858 / 0.866 at 10 / 7.5 / 5, the cone 0.859 /
#: 0.855 / 0.843 (docs/results.md, section 10). With the size hold at 0.9 from step 200, 5 beat
#: 7.5 on every primitive's mean over seeds 0-2: cube 0.887 / 0.872, sphere 0.939 / 0.936,
#: cylinder 0.875 / 0.868, cone 0.840 / 0.839, torus 0.853 / 0.834 (section 11).
METHOD_GUIDANCE = {"dreamfusion": 10.0, "latent-nerf": 5.0}
#: Whether the size hold (``warpnerf.size_hold``) is on, per (backend, method), when
#: ``GenerateConfig.size_hold`` is not given: Latent-NeRF on TensoRF (the hold needs a density
#: separate from the colour). At guidance 7.5, holding at 0.9 of the prior's area from step 200
#: on, over seeds 0 / 1 / 2: the torus 0.851 / 0.817 / 0.834 (0.823 / 0.849 / 0.779 holding at 1
#: from step 25; 0.801 unheld at seed 0), the cylinder 0.897 / 0.882 / 0.826 (0.858 / 0.854 /
#: 0.826), the sphere 0.940 / 0.936 / 0.931 (0.962 / 0.944 / 0.924), the frog 0.769 (0.720);
#: the cone never reaches that size. At guidance 5 (the default since): the torus 0.874 /
#: 0.841 / 0.843 (docs/results.md, section 11). Against the unguided target at 0.96, in 1200-step
#: runs, the cube holds too: 0.912 at seed 0, held at step 475 (section 12).
METHOD_SIZE_HOLD = {("tensorf", "latent-nerf"): True}


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a generation run (stored as ``config.json``)."""

    prompt: str
    """The text prompt (without a view word; the view word is appended per camera)."""
    method: str = "dreamfusion"
    """``dreamfusion`` (RGB head + VAE) or ``latent-nerf`` (latent head)."""
    steps: int | None = None
    """Optimizer steps; None: the method's default (``DEFAULT_STEPS``)."""
    seed: int = 0
    """Seed of the run's generator and of the field's initialisation."""
    prior: str | None = None
    """A diffusers prior folder; None is the embedded prior."""
    guidance_scale: float | None = None
    """Classifier-free guidance scale of SDS; None: the method's default (``METHOD_GUIDANCE``)."""
    t_min: float = 0.02
    """Lowest t as a fraction of the prior's timesteps."""
    t_schedule: str = "constant"
    """Max-t schedule (``sds.parse_t_schedule``): constant, constant:V, linear:END, ..."""
    weighting: str = "sds"
    """w(t): one of ``sds.WEIGHTINGS``."""
    batch: int = 2
    """Cameras per step."""
    resolution: int = 32
    """DreamFusion render side, upsampled (bilinear) to the prior's image size when lower.
    32 measured against 64 on the cube, side by side (1 torch thread, a busy machine): 0.37 vs
    1.05 s/step (28.5k vs 114k samples) and IoU 0.848 vs 0.844 after 600 steps."""
    lr: float | None = None
    """Adam learning rate of the hash table or the TensoRF factors; None: the backend and
    method's default (``METHOD_OPTIM``, else ``BASE_OPTIM``)."""
    lr_mlp: float = 1e-3
    """Adam learning rate of the MLP."""
    lr_decay: float = 1.0
    """Factor every learning rate is multiplied by over the run, exponentially in the step:
    ``lr(step) = lr * lr_decay ** (step / steps)`` (1: constant)."""
    lambda_opacity: float = 0.0
    """Weight of the opacity sparsity regulariser."""
    lambda_entropy: float | None = None
    """Weight of the opacity entropy regulariser; None: the backend and method's default
    (``METHOD_OPTIM``, else ``BASE_OPTIM``)."""
    entropy_ramp: float = 0.0
    """Fraction of the run over which the entropy weight rises linearly from 0 to
    ``lambda_entropy`` (stable-dreamfusion ramps over half the run); 0: full weight from the
    first step."""
    perp_neg: float | None = None
    """Weight of view-negative Perp-Neg guidance (``sds.PerpNeg``: back views take the front
    view's prompt as their negative, front views the back's); 0: plain CFG; None: the method's
    default (``METHOD_PERP_NEG``). Costs one more U-Net pass per front or back camera."""
    lambda_orientation: float = 1e-2
    """Weight of the orientation regulariser (shaded steps)."""
    grid_resolution: int = 64
    """Occupancy-grid cells per axis."""
    grid_warmup: int = 256
    """Steps during which grid updates evaluate every cell."""
    grid_every: int = 16
    """Steps between occupancy-grid updates."""
    checkpoint_every: int = 100
    """Steps between checkpoints (a kill loses at most this many)."""
    log_every: int = 10
    """Steps between lines of metrics.jsonl."""
    cameras: CameraRanges = TRAINING_RANGES
    """The box the step's cameras are drawn from (default: the benchmark's training box)."""
    backend: str = DEFAULT_BACKEND
    """The representation, one of ``BACKENDS``: ``ngp`` and ``nerfacto`` use ``field``,
    ``tensorf`` uses ``tensorf``; ``ngp`` and ``tensorf`` sample through the occupancy grid,
    ``nerfacto`` through the proposal networks of ``proposal``."""
    lambda_interlevel: float = 1.0
    """Weight of the proposal networks' interlevel loss (nerfacto)."""
    lambda_distortion: float = 0.0
    """Weight of the Mip-NeRF 360 distortion loss (nerfacto)."""
    lambda_tv: float = 0.0
    """Weight of the TensoRF planes' total variation (tensorf)."""
    lambda_l1: float = 0.0
    """Weight of the L1 norm of TensoRF's density factors (tensorf)."""
    latent_opacity_gain: float = 2.0
    """Latent-NeRF: the exponent k of the VAE-calibrated blend ``methods.gain_opacity`` (1: the
    linear blend). 2 fits the embedded VAE (``methods.measure_opacity_gain``: 2.05); measure it
    for another prior."""
    latent_background: str = "white"
    """Latent-NeRF's background latents, one of ``methods.LATENT_BACKGROUNDS``: ``white``, the
    white image's latent, or ``encoded``, the VAE's own background around each step's render
    (``methods.encoded_background``: no growth, but 1.45x the step, and with the entropy weight
    it needs, 100, better cubes and cylinders and worse spheres, cones, tori and castles;
    docs/results.md, section 7)."""
    size_hold: bool | None = None
    """Latent-NeRF on TensoRF: freeze the density once the object is as big as the prior's own
    samples of the prompt (``warpnerf.size_hold``); None: the default (``METHOD_SIZE_HOLD``)."""
    hold: SizeHoldConfig = dc_field(default_factory=SizeHoldConfig)
    """The size hold's check interval and target samples."""
    encoded_from: float = 0.0
    """Latent-NeRF with ``latent_background="encoded"``: the fraction of the run rendered over
    the white latent before the encoded background takes over (0: encoded from the first
    step). The white latent shapes the object early; from then on the encoded one stops the
    growth it would cause (docs/results.md, section 8)."""
    field: FieldConfig = dc_field(default_factory=FieldConfig)
    render: RenderConfig = dc_field(default_factory=RenderConfig)
    shading: methods.ShadingConfig = dc_field(default_factory=methods.ShadingConfig)
    tensorf: object | None = None
    """``warpnerf.tensorf.TensoRFConfig`` (filled with its defaults for the tensorf backend)."""
    proposal: object | None = None
    """``warpnerf.proposal.ProposalConfig`` (filled with its defaults for nerfacto)."""

    def __post_init__(self) -> None:
        if not isinstance(self.prompt, str) or not self.prompt.strip():
            raise ValueError(f"prompt must be a non-empty string, got {self.prompt!r}")
        if self.method not in methods.METHODS:
            raise ValueError(f"method must be one of {methods.METHODS}, got {self.method!r}")
        if self.steps is None:
            object.__setattr__(self, "steps", DEFAULT_STEPS[self.method])
        for name, value in method_defaults(self.backend, self.method).items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        _checks.check_float("perp_neg", self.perp_neg, low=0.0, high=100.0)
        _checks.check_float("entropy_ramp", self.entropy_ramp, low=0.0, high=1.0)
        _checks.check_int("steps", self.steps, low=1)
        _checks.check_int("seed", self.seed, low=0)
        _checks.check_float("guidance_scale", self.guidance_scale, low=0.0)
        sds.timestep_bounds(self.t_min, 0.98 if self.t_min <= 0.98 else 1.0, 1000)
        sds.parse_t_schedule(self.t_schedule)
        if self.weighting not in sds.WEIGHTINGS:
            raise ValueError(
                f"weighting must be one of {tuple(sds.WEIGHTINGS)}, got {self.weighting!r}"
            )
        _checks.check_int("batch", self.batch, low=1, high=64)
        _checks.check_int("resolution", self.resolution, low=4, high=512)
        for name in ("lr", "lr_mlp"):
            _checks.check_float(name, getattr(self, name), positive=True)
        _checks.check_float("lr_decay", self.lr_decay, positive=True, high=1.0)
        for name in ("lambda_opacity", "lambda_entropy", "lambda_orientation"):
            _checks.check_float(name, getattr(self, name), low=0.0)
        _checks.check_int("grid_resolution", self.grid_resolution, low=8, high=512)
        _checks.check_int("grid_warmup", self.grid_warmup, low=0)
        _checks.check_int("grid_every", self.grid_every, low=1)
        _checks.check_int("checkpoint_every", self.checkpoint_every, low=1)
        _checks.check_int("log_every", self.log_every, low=1)
        for name in ("lambda_interlevel", "lambda_distortion", "lambda_tv", "lambda_l1"):
            _checks.check_float(name, getattr(self, name), low=0.0)
        _checks.check_float("latent_opacity_gain", self.latent_opacity_gain, low=1.0, high=16.0)
        methods.check_latent_background(self.latent_background)
        _checks.check_float("encoded_from", self.encoded_from, low=0.0, high=1.0)
        if not isinstance(self.size_hold, bool):
            raise TypeError(f"size_hold must be a bool, got {self.size_hold!r}")
        if not isinstance(self.hold, SizeHoldConfig):
            raise TypeError(f"hold must be a SizeHoldConfig, got {type(self.hold).__name__}")
        if self.size_hold and (self.method, self.backend) != ("latent-nerf", "tensorf"):
            raise ValueError(
                "size_hold needs method 'latent-nerf' on backend 'tensorf' (its density is "
                f"separate from its colour), got {self.method!r} on {self.backend!r}"
            )
        if self.encoded_from and self.latent_background != "encoded":
            raise ValueError(
                f"encoded_from needs latent_background 'encoded', got {self.latent_background!r}"
            )
        head = "albedo" if self.method == "dreamfusion" else "latent"
        if self.field.head != head:
            object.__setattr__(self, "field", replace(self.field, head=head))
        if self.backend == "tensorf" and self.tensorf is None:
            from warpnerf.tensorf import TensoRFConfig

            object.__setattr__(self, "tensorf", TensoRFConfig(**METHOD_TENSORF[self.method]))
        resolve_backend(self, head)

    @classmethod
    def from_dict(cls, data: dict) -> GenerateConfig:
        data = dict(data)
        data.setdefault("backend", "ngp")  # run folders from before backends were hash-grid runs
        data.setdefault("latent_opacity_gain", 1.0)  # ... and from before the calibrated blend
        data.setdefault("size_hold", False)  # ... and from before the size hold
        # ... and from before the hold's warm-up (session 9's holds could come at any check) and
        # its guidance (sessions 9 and 10 sampled the target at the prior's recommended scale)
        data["hold"] = SizeHoldConfig(**{"warmup": 0, "guidance": None, **data.get("hold", {})})
        data["field"] = FieldConfig.from_dict(data["field"])
        data["render"] = RenderConfig(**data["render"])
        data["shading"] = methods.ShadingConfig(**data["shading"])
        data["cameras"] = CameraRanges(**{k: tuple(v) for k, v in data["cameras"].items()})
        return cls(**sub_configs_from_dict(data))

    def to_dict(self) -> dict:
        return sub_configs_to_dict(self)


def method_defaults(backend: str, method: str) -> dict:
    """The defaults of the ``GenerateConfig`` fields left None (``lr``, ``lambda_entropy``,
    ``perp_neg``, ``size_hold``, ``guidance_scale``) for a run of ``method`` on ``backend``."""
    optim = {**BASE_OPTIM, **METHOD_OPTIM.get((backend, method), {})}
    return {
        **optim,
        "perp_neg": METHOD_PERP_NEG[method],
        "size_hold": METHOD_SIZE_HOLD.get((backend, method), False),
        "guidance_scale": METHOD_GUIDANCE[method],
    }


def resolve_backend(cfg, head: str) -> None:
    """Check ``cfg.backend`` and fill (or check) its sub-config on the frozen dataclass ``cfg``
    (a ``GenerateConfig`` or a ``FitConfig``): ``tensorf`` gets a ``TensoRFConfig`` with the
    given head and ``cfg.field``'s latent channels, ``nerfacto`` a ``ProposalConfig``; the other
    backends must not carry them."""
    if cfg.backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {cfg.backend!r}")
    from warpnerf.proposal import ProposalConfig
    from warpnerf.tensorf import TensoRFConfig

    for name, backend, kind in (
        ("tensorf", "tensorf", TensoRFConfig),
        ("proposal", "nerfacto", ProposalConfig),
    ):
        sub = getattr(cfg, name)
        if cfg.backend != backend:
            if sub is not None:
                raise ValueError(f"{name} options need backend {backend!r}, got {cfg.backend!r}")
            continue
        sub = kind() if sub is None else sub
        if not isinstance(sub, kind):
            raise TypeError(f"{name} must be a {kind.__name__}, got {type(sub).__name__}")
        if name == "tensorf" and (
            sub.head != head or sub.latent_channels != cfg.field.latent_channels
        ):
            sub = replace(sub, head=head, latent_channels=cfg.field.latent_channels)
        object.__setattr__(cfg, name, sub)


def sub_configs_from_dict(data: dict) -> dict:
    """``data`` (a config's dict) with its ``tensorf`` / ``proposal`` dicts made configs."""
    if data.get("tensorf") is not None:
        from warpnerf.tensorf import TensoRFConfig

        data["tensorf"] = TensoRFConfig.from_dict(data["tensorf"])
    if data.get("proposal") is not None:
        from warpnerf.proposal import ProposalConfig

        data["proposal"] = ProposalConfig.from_dict(data["proposal"])
    return data


def sub_configs_to_dict(cfg) -> dict:
    """``asdict(cfg)`` with its ``tensorf`` / ``proposal`` configs as their own dicts."""
    data = asdict(cfg)
    for name in ("tensorf", "proposal"):
        value = getattr(cfg, name)
        data[name] = None if value is None else value.to_dict()
    return data


def entropy_ramp_factor(step: int, steps: int, ramp: float) -> float:
    """The entropy weight's factor at ``step`` of ``steps``: ``min(1, step / (ramp * steps))``
    (1 throughout when ``ramp`` is 0)."""
    if ramp <= 0.0:
        return 1.0
    return min(1.0, step / (ramp * steps))


def build_field(cfg, generator: torch.Generator | None = None):
    """The field of a run config: ``NeRFField(cfg.field)``, or ``TensoRFField(cfg.tensorf)`` for
    the tensorf backend."""
    if getattr(cfg, "backend", "ngp") == "tensorf":
        from warpnerf.tensorf import TensoRFField

        return TensoRFField(cfg.tensorf, generator)
    return NeRFField(cfg.field, generator)


def build_grid(cfg, generator: torch.Generator | None = None):
    """The sampler of a run config: the occupancy grid (``grid_resolution``, ``grid_warmup``,
    ``grid_every``, ``field.aabb``; shared by generation and ``fit``), or for the nerfacto backend
    the proposal networks of ``cfg.proposal``."""
    if getattr(cfg, "backend", "ngp") == "nerfacto":
        from warpnerf.proposal import ProposalSampler

        return ProposalSampler(cfg.proposal, generator)
    return OccupancyGrid(
        cfg.grid_resolution,
        cfg.field.aabb,
        warmup_steps=cfg.grid_warmup,
        evaluate_every=cfg.grid_every,
    )


def build_optimizer(field, lr: float, lr_mlp: float, sampler=None) -> torch.optim.Adam:
    """Adam (eps 1e-15 as Instant-NGP) over the field's groups (``field.param_groups``: the
    table or factors at ``lr``, the MLP at ``lr_mlp``) and a trainable sampler's (``lr``)."""
    params = field.param_groups(lr, lr_mlp)
    if sampler is not None and hasattr(sampler, "param_groups"):
        params += sampler.param_groups(lr)
    return torch.optim.Adam(params, betas=(0.9, 0.99), eps=1e-15)


def atomic_save(obj, path: Path) -> None:
    """torch.save to a temp file in the same folder, then rename over ``path``."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Trainer:
    """The state of one run and its step (module docstring).

    Args:
        config: the run's configuration.
        prior: a loaded prior (``warpnerf.prior.load_prior``); its vocabulary is checked here.
    """

    def __init__(self, config: GenerateConfig, prior) -> None:
        self.config, self.prior = config, prior
        cfg = config
        self.schedule = sds.parse_t_schedule(cfg.t_schedule)
        self.weighting = sds.WEIGHTINGS[cfg.weighting]
        self._embeddings: dict[str, torch.Tensor] = {}
        self.embedding("front")  # a prompt the prior cannot know fails here, before any work
        if cfg.method == "latent-nerf" and cfg.field.latent_channels != prior.latent_channels:
            fixed = replace(cfg.field, latent_channels=prior.latent_channels)
            self.config = cfg = replace(cfg, field=fixed)
        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.field = build_field(cfg, self.generator)
        self.grid = build_grid(cfg, self.generator)
        self.optimizer = build_optimizer(self.field, cfg.lr, cfg.lr_mlp, self.grid)
        self._base_lrs = [group["lr"] for group in self.optimizer.param_groups]
        if cfg.method == "dreamfusion":
            self.background = torch.ones(3)
        else:
            self.background = methods.white_latent(prior)
        self.size_hold = SizeHold(cfg.hold) if cfg.size_hold else None
        self.step = 0
        self.elapsed_s = 0.0  #: seconds spent in train_step, over every session of the run

    def num_parameters(self) -> int:
        """Trainable parameters of the field and of the sampler (nerfacto's proposal networks)."""
        own = sum(p.numel() for p in self.grid.parameters() if p.requires_grad)
        return self.field.num_parameters() + own

    def embedding(self, word: str) -> torch.Tensor:
        """[1, L, D] text embedding of "<prompt>, <word> view" (cached per view word)."""
        if word not in self._embeddings:
            text = f"{self.config.prompt}, {word} view"
            with torch.no_grad():
                self._embeddings[word] = self.prior.encode_text([text]).float()
        return self._embeddings[word]

    def latents(self, cameras, shading: str, lights):
        """The method's latents [B, C, h, w] (with gradient) and its render."""
        cfg = self.config
        if cfg.method == "dreamfusion":
            return methods.dreamfusion_latents(
                self.field,
                self.grid,
                cameras,
                self.prior,
                resolution=cfg.resolution,
                shading=shading,
                light_dirs=lights,
                background=self.background,
                render=cfg.render,
            )
        return methods.latent_nerf_latents(
            self.field,
            self.grid,
            cameras,
            self.prior,
            background=self.background,
            render=cfg.render,
            opacity_gain=cfg.latent_opacity_gain,
            latent_background=self.latent_background_now(),
        )

    def latent_background_now(self) -> str:
        """Latent-NeRF's background at this step: ``white`` during the first ``encoded_from``
        of an ``encoded`` run, else ``config.latent_background``."""
        cfg = self.config
        if cfg.latent_background == "encoded" and self.step < round(cfg.encoded_from * cfg.steps):
            return "white"
        return cfg.latent_background

    def train_step(self) -> dict:
        """One optimizer step; returns its log record."""
        cfg, gen, step = self.config, self.generator, self.step
        cameras = sample_training_cameras(
            cfg.batch, gen, ranges=cfg.cameras, resolution=cfg.resolution
        )
        shading = "latent"  # Latent-NeRF composites its latent head as it is
        if cfg.method == "dreamfusion":
            shading = methods.choose_shading(step, cfg.steps, cfg.shading, gen)
        lights = None
        if shading not in ("albedo", "latent"):
            lights = methods.jittered_lights(cameras, cfg.shading.light_jitter, gen)
        latents, out = self.latents(cameras, shading, lights)
        words = cameras.view_words()
        text = torch.cat([self.embedding(w) for w in words])
        t_max = self.schedule.t_max(step, cfg.steps)
        t = sds.sample_timesteps(
            cfg.batch,
            cfg.t_min,
            max(t_max, cfg.t_min),
            self.prior.num_train_timesteps,
            gen,
            device=self.prior.device,
        )
        negative = None
        if cfg.perp_neg:
            opposite = [sds.OPPOSITE_VIEW.get(w) for w in words]
            negative = sds.PerpNeg(
                torch.cat([self.embedding(o or w) for o, w in zip(opposite, words, strict=True)]),
                torch.tensor([o is not None for o in opposite]),
                cfg.perp_neg,
            )
        result = sds.sds_gradient(
            self.prior,
            latents,
            text,
            t,
            cfg.guidance_scale,
            self.weighting,
            generator=gen,
            negative=negative,
        )
        loss_sds = sds.sds_loss(latents, result.grad) / cfg.batch
        opacity = out.opacity.clamp(1e-5, 1.0 - 1e-5)
        loss = loss_sds
        if cfg.lambda_opacity:
            loss = loss + cfg.lambda_opacity * (out.opacity**2 + 0.01).sqrt().mean()
        weight = cfg.lambda_entropy * entropy_ramp_factor(step, cfg.steps, cfg.entropy_ramp)
        if weight:
            entropy = -(opacity * opacity.log() + (1 - opacity) * (1 - opacity).log()).mean()
            loss = loss + weight * entropy
        if cfg.lambda_orientation and out.orientation is not None:
            loss = loss + cfg.lambda_orientation * out.orientation
        if cfg.lambda_interlevel and out.interlevel is not None:
            loss = loss + cfg.lambda_interlevel * out.interlevel
        if cfg.lambda_distortion and out.distortion is not None:
            loss = loss + cfg.lambda_distortion * out.distortion
        if cfg.lambda_tv and hasattr(self.field, "tv_loss"):
            loss = loss + cfg.lambda_tv * self.field.tv_loss()
        if cfg.lambda_l1 and hasattr(self.field, "l1_density"):
            loss = loss + cfg.lambda_l1 * self.field.l1_density()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        scale = cfg.lr_decay ** (step / cfg.steps)
        for group, base in zip(self.optimizer.param_groups, self._base_lrs, strict=True):
            group["lr"] = base * scale
        self.optimizer.step()
        self.grid.update(step, self.field.density, cfg.render.step_size, gen)
        self.step += 1
        self.schedule.observe(step, occupied=self.grid.occupied_fraction, total_steps=cfg.steps)
        hold = {}
        if (
            self.size_hold is not None
            and self.size_hold.held_at is None
            and self.step % cfg.hold.every == 0
        ):
            hold["size_ratio"] = self.check_size()
        return {
            "step": self.step,
            "loss": float(loss.detach()),
            "loss_sds": float(loss_sds.detach()),
            "grad_norm": float(result.grad.norm() / math.sqrt(cfg.batch)),
            "t": t.tolist(),
            "t_max": t_max,
            "shading": shading,
            "view": words,
            "opacity": float(out.opacity.detach().mean()),
            "samples": out.n_samples,
            "occupied": self.grid.occupied_fraction,
            **hold,
        }

    def check_size(self) -> float:
        """One check of the size hold (``warpnerf.size_hold``): the prior's target the first
        time, then the render's area, and the hold once it reaches the target; returns the ratio
        render / prior."""
        if self.size_hold.target is None:
            self.sample_size_target()
        ratio = self.size_hold.update(render_area(self), self.step)
        self._freeze_if_held()
        return ratio

    def sample_size_target(self) -> None:
        """The size hold's target: the area of the prior's own samples of the prompt (seconds;
        done at the first check, or earlier by whoever wants it out of the way)."""
        cfg = self.config
        self.size_hold.target = prior_area(
            self.prior,
            cfg.prompt,
            cfg.hold.samples_per_view,
            cfg.hold.ddim_steps,
            cfg.seed,
            cfg.hold.guidance,
        )

    def size_hold_state(self) -> dict | None:
        """The size hold's state (``SizeHold.state_dict``), None for a run without it: what the
        checkpoint, the run's summary and an experiment's result record."""
        return None if self.size_hold is None else self.size_hold.state_dict()

    def _freeze_if_held(self) -> None:
        if self.size_hold is not None and self.size_hold.held_at is not None:
            for p in self.field.density_parameters():
                p.requires_grad_(False)

    # ---------------------------------------------------------------- checkpoints

    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "field": self.field.state_dict(),
            "grid": self.grid.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "schedule": self.schedule.to_config(),
            "size_hold": self.size_hold_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = int(state["step"])
        self.elapsed_s = float(state.get("elapsed_s", 0.0))
        self.field.load_state_dict(state["field"])
        self.grid.load_state_dict(state["grid"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.schedule = sds.schedule_from_config(state["schedule"])
        if self.size_hold is not None and state.get("size_hold") is not None:
            self.size_hold.load_state_dict(state["size_hold"])
            self._freeze_if_held()

    def save(self, path: Path) -> None:
        atomic_save(self.state_dict(), path)


def load_checkpoint(path: Path) -> dict:
    """The checkpoint's dict, or ValueError naming the file when it cannot be read."""
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as err:  # a truncated or foreign file
        raise ValueError(f"cannot read checkpoint {path}: {err}") from None
