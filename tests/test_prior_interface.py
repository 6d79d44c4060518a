"""The prior interface on tiny randomly initialised folders that these tests write themselves.

Two layouts: the embedded prior's (word-level PreTrainedTokenizerFast, DDPM scheduler with
v-prediction, warpnerf_prior.json) and Stable Diffusion v1's (byte-level BPE CLIPTokenizer from
vocab.json + merges.txt, PNDM scheduler config, epsilon prediction, latents at 1/8).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from warpnerf.prior import interface
from warpnerf.prior.cached import CachedPrior
from warpnerf.prior.interface import DiffusersPrior, load_prior
from warpnerf.prior.oracle import OraclePrior
from warpnerf.prior.schedule import PREDICTION_TYPES, ddim_scheduler, epsilon_from_prediction

WORDS = ["a", "frog", "red", "cube", ",", "view", "front", "side", "back", "top"]


def _word_tokenizer(folder: Path) -> int:
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(["[PAD]", "[UNK]", "[BOS]", "[EOS]", *WORDS])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()]
    )
    tok.post_processor = processors.TemplateProcessing(
        single="[BOS] $A [EOS]", special_tokens=[("[BOS]", 2), ("[EOS]", 3)]
    )
    PreTrainedTokenizerFast(
        tokenizer_object=tok,
        model_max_length=12,
        pad_token="[PAD]",
        unk_token="[UNK]",
        bos_token="[BOS]",
        eos_token="[EOS]",
    ).save_pretrained(folder)
    return len(vocab)


def _clip_tokenizer(folder: Path) -> int:
    """A minimal byte-level BPE vocabulary: every byte symbol, alone and word-final, + 3 merges."""
    keep = [*range(ord("!"), ord("~") + 1), *range(0xA1, 0xAD), *range(0xAE, 0x100)]
    extra = [b for b in range(256) if b not in keep]
    symbols = [chr(b) for b in keep] + [chr(256 + i) for i in range(len(extra))]
    merges = ["f r", "fr o", "fro g</w>"]
    tokens = [*symbols, *(s + "</w>" for s in symbols), "fr", "fro", "frog</w>"]
    vocab = {t: i for i, t in enumerate([*tokens, "<|startoftext|>", "<|endoftext|>"])}
    folder.mkdir(parents=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    config = {
        "tokenizer_class": "CLIPTokenizer",
        "model_max_length": 10,
        "bos_token": "<|startoftext|>",
        "eos_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>",
        "pad_token": "<|endoftext|>",
    }
    (folder / "tokenizer_config.json").write_text(json.dumps(config))
    return len(vocab)


def write_tiny_prior(root: Path, layout: str) -> Path:
    """A randomly initialised prior folder: 64x64 RGB <-> 4 x 16 x 16 ("embedded") or
    4 x 8 x 8 ("sd") latents, a 1-layer CLIP text encoder of width 16."""
    from diffusers import AutoencoderKL, DDPMScheduler, PNDMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    embedded = layout == "embedded"
    n_vocab = (_word_tokenizer if embedded else _clip_tokenizer)(root / "tokenizer")
    torch.manual_seed(0)
    text = CLIPTextConfig(
        vocab_size=n_vocab,
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=12,
    )
    CLIPTextModel(text).save_pretrained(root / "text_encoder")
    blocks = (8, 8, 16) if embedded else (8, 8, 16, 16)
    AutoencoderKL(
        down_block_types=("DownEncoderBlock2D",) * len(blocks),
        up_block_types=("UpDecoderBlock2D",) * len(blocks),
        block_out_channels=blocks,
        layers_per_block=1,
        latent_channels=4,
        norm_num_groups=4,
        sample_size=64,
        scaling_factor=0.8 if embedded else 0.18215,
    ).save_pretrained(root / "vae")
    UNet2DConditionModel(
        sample_size=64 // 2 ** (len(blocks) - 1),
        block_out_channels=(16, 32),
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        layers_per_block=1,
        cross_attention_dim=16,
        attention_head_dim=4,
        norm_num_groups=8,
    ).save_pretrained(root / "unet")
    schedule = {"beta_schedule": "scaled_linear", "beta_start": 0.00085, "beta_end": 0.012}
    if embedded:
        DDPMScheduler(prediction_type="v_prediction", **schedule).save_pretrained(
            root / "scheduler"
        )
        record = {"guidance_scale": 6.0, "vocabulary": WORDS}
        (root / "warpnerf_prior.json").write_text(json.dumps(record))
    else:
        PNDMScheduler(prediction_type="epsilon", **schedule).save_pretrained(root / "scheduler")
    index = {
        "_class_name": "StableDiffusionPipeline",
        "vae": ["diffusers", "AutoencoderKL"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "PreTrainedTokenizerFast" if embedded else "CLIPTokenizer"],
        "scheduler": ["diffusers", "DDPMScheduler" if embedded else "PNDMScheduler"],
        "safety_checker": [None, None],
    }
    (root / "model_index.json").write_text(json.dumps(index))
    return root


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("priors")
    return {k: write_tiny_prior(base / k, k) for k in ("embedded", "sd")}


def _diffusers_prior(folder):
    """The loader under test, without the cache that ``load_prior`` puts in front of it."""
    return DiffusersPrior(folder, torch.device("cpu"), torch.float32, "frozen")


@pytest.fixture(scope="module")
def embedded(folders):
    return _diffusers_prior(folders["embedded"])


@pytest.fixture(scope="module")
def sd(folders):
    return _diffusers_prior(folders["sd"])


def test_load_prior_puts_the_cache_in_front_of_both_layouts(folders, sd, monkeypatch, tmp_path):
    monkeypatch.setenv("WARPNERF_CACHE_DIR", str(tmp_path))
    for _ in range(2):  # cold, then warm
        cached = load_prior(folders["sd"])
        assert isinstance(cached, CachedPrior)
        prompts = ["an open vocabulary takes any words", "a red cube"]
        assert torch.equal(cached.encode_text(prompts), sd.encode_text(prompts))
        x = torch.randn(2, sd.latent_channels, 8, 8, generator=torch.Generator().manual_seed(0))
        t, emb = torch.tensor([5, 500]), sd.encode_text(prompts)
        assert torch.equal(cached.predict_noise(x, t, emb), sd.predict_noise(x, t, emb))
    assert cached.full is None and not cached.closed_vocabulary


def test_attributes_and_shapes(embedded, sd):
    assert (embedded.latent_channels, embedded.latent_scale, embedded.image_size) == (4, 4, 64)
    assert (sd.latent_channels, sd.latent_scale, sd.image_size) == (4, 8, 64)
    assert embedded.guidance_scale == 6.0 and sd.guidance_scale == interface.SD_GUIDANCE_SCALE
    assert (
        embedded.alphas_cumprod.shape == (1000,) and embedded.alphas_cumprod.dtype == torch.float32
    )
    for prior, side in ((embedded, 16), (sd, 8)):
        emb = prior.encode_text(["a frog, front view", "a red cube"])
        assert emb.shape == (2, 12 if prior is embedded else 10, 16)
        rgb = torch.rand(2, 64, 64, 3, generator=torch.Generator().manual_seed(1))
        latents = prior.encode_image(rgb)
        assert latents.shape == (2, 4, side, side)
        images = prior.decode_latents(latents)
        assert images.shape == (2, 64, 64, 3) and 0.0 <= images.min() <= images.max() <= 1.0
        eps = prior.predict_noise(latents, torch.tensor([3, 900]), emb)
        assert eps.shape == latents.shape and not eps.requires_grad


def test_text_embeddings_are_cached_per_prompt(embedded):
    calls = []
    original = embedded._embed

    def counting(prompts):
        calls.append(list(prompts))
        return original(prompts)

    embedded._embed = counting
    try:
        first = embedded.encode_text(["a frog, side view", "a frog, back view"])
        again = embedded.encode_text(
            ["a frog, back view", "a frog, side view", "a frog, back view"]
        )
    finally:
        embedded._embed = original
    assert calls == [["a frog, side view", "a frog, back view"]]
    torch.testing.assert_close(again[0], first[1], rtol=0, atol=0)
    torch.testing.assert_close(again[1], first[0], rtol=0, atol=0)
    assert embedded.encode_unconditional().shape == (1, 12, 16)


def _abar_diffusers(prediction_type: str = "epsilon", **config):
    from diffusers import DDPMScheduler

    return DDPMScheduler(prediction_type=prediction_type, **config).alphas_cumprod.double()


def test_v_prediction_is_converted_to_epsilon(embedded):
    """eps = sqrt(abar) v + sqrt(1 - abar) x_t, abar from diffusers' own DDPM scheduler."""
    g = torch.Generator().manual_seed(2)
    x = torch.randn(3, 4, 16, 16, generator=g)
    t = torch.tensor([0, 400, 999])
    emb = embedded.encode_text(["a frog", "a red cube", "a frog, top view"])
    v = embedded.unet(x, t, encoder_hidden_states=emb).sample.double()
    abar = _abar_diffusers(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    a = abar[t].view(-1, 1, 1, 1)
    expected = a.sqrt() * v + (1 - a).sqrt() * x.double()
    # float32 UNet output vs float64 arithmetic on it: only the final cast rounds.
    torch.testing.assert_close(
        embedded.predict_noise(x, t, emb).double(), expected, rtol=1e-6, atol=1e-6
    )
    assert embedded.prediction_type == "v_prediction"


def test_epsilon_prediction_passes_through(sd):
    x = torch.randn(2, 4, 8, 8, generator=torch.Generator().manual_seed(3))
    t = torch.tensor([10, 700])
    emb = sd.encode_text(["a frog", ""])
    out = sd.unet(x, t, encoder_hidden_states=emb).sample
    torch.testing.assert_close(sd.predict_noise(x, t, emb), out, rtol=0, atol=0)


def test_guided_prediction_combines_branches(embedded):
    x = torch.randn(2, 4, 16, 16, generator=torch.Generator().manual_seed(4))
    t = torch.tensor([50, 600])
    cond = embedded.encode_text(["a frog", "a red cube"])
    uncond = embedded.encode_unconditional().expand(2, -1, -1)
    eps_c = embedded.predict_noise(x, t, cond)
    eps_u = embedded.predict_noise(x, t, uncond)
    guided = embedded.predict_noise_cfg(x, t, cond, 7.5)
    # batching the two branches changes the summation order only: float32 rounding.
    torch.testing.assert_close(guided, eps_u + 7.5 * (eps_c - eps_u), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "config",
    [
        {"beta_schedule": "linear"},
        {"beta_schedule": "scaled_linear", "beta_start": 0.00085, "beta_end": 0.012},
        {"beta_schedule": "squaredcos_cap_v2"},
        {
            "beta_schedule": "scaled_linear",
            "beta_start": 0.00085,
            "beta_end": 0.012,
            "rescale_betas_zero_snr": True,
        },
    ],
)
def test_schedule_is_the_training_schedulers(config):
    """The prior's table is DDPM's (what the UNet trained under), bit for bit."""
    ours = ddim_scheduler({"num_train_timesteps": 1000, "prediction_type": "sample", **config})
    theirs = _abar_diffusers(**config)
    assert ours.config.prediction_type == "epsilon"  # the sampler is fed Prior.predict_noise
    abar = ours.alphas_cumprod.double()
    if config.get("rescale_betas_zero_snr"):
        assert theirs[-1] == 0 and abar[-1] == 2.0**-24  # so that x0 stays finite at t = T-1
        abar, theirs = abar[:-1], theirs[:-1]
    torch.testing.assert_close(abar, theirs, rtol=0, atol=0)


def test_schedule_errors_name_the_config():
    with pytest.raises(ValueError, match="here: beta_schedule must be one of"):
        ddim_scheduler({"beta_schedule": "cubic"}, "here")
    with pytest.raises(ValueError, match="num_train_timesteps must be an integer >= 2"):
        ddim_scheduler({"num_train_timesteps": 1})


def test_loaded_prior_reads_its_schedulers_table(embedded, sd):
    """alphas_cumprod is the loaded scheduler object's own table (one source of truth)."""
    for prior in (embedded, sd):
        torch.testing.assert_close(
            prior.alphas_cumprod, prior.scheduler.alphas_cumprod, rtol=0, atol=0
        )
    abar = _abar_diffusers(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    torch.testing.assert_close(embedded.alphas_cumprod.double(), abar, rtol=0, atol=0)


@pytest.mark.parametrize("prediction_type", PREDICTION_TYPES)
def test_prediction_conversion_matches_diffusers(prediction_type):
    """epsilon_from_prediction against the x0 that diffusers' DDIM step derives from the output."""
    from diffusers import DDIMScheduler

    ddim = DDIMScheduler(prediction_type=prediction_type, clip_sample=False)
    ddim.set_timesteps(10)
    g = torch.Generator().manual_seed(6)
    x, out = torch.randn(2, 4, 8, 8, generator=g), torch.randn(2, 4, 8, 8, generator=g)
    for t in (1, 500, 999):
        a = ddim.alphas_cumprod[t].double()
        theirs = ddim.step(out, t, x).pred_original_sample.double()
        eps = epsilon_from_prediction(out.double(), x.double(), a.view(1, 1, 1, 1), prediction_type)
        ours = (x.double() - (1 - a).sqrt() * eps) / a.sqrt()
        # diffusers computes x0 in float32: a few ulps of its largest value (~600 at t = 999).
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-6 * float(theirs.abs().max()))


def test_encode_image_is_differentiable(folders):
    """Autograd through the VAE encoder matches a float64 central finite difference."""
    prior = load_prior(folders["embedded"], dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    rgb = torch.rand(1, 64, 64, 3, generator=g, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(1, 4, 16, 16, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad((prior.encode_image(rgb) * weights).sum(), rgb)
    assert grad.abs().sum() > 0
    h = 1e-6
    for pixel in [(0, 20, 31, 1), (0, 5, 60, 2)]:
        plus, minus = rgb.detach().clone(), rgb.detach().clone()
        plus[pixel] += h
        minus[pixel] -= h
        with torch.no_grad():
            diff = ((prior.encode_image(plus) - prior.encode_image(minus)) * weights).sum()
        # central difference error O(h^2) plus float64 rounding / h: ~1e-9 relative.
        torch.testing.assert_close(grad[pixel], diff / (2 * h), rtol=1e-6, atol=1e-9)


def test_parameters_are_frozen(embedded, sd):
    for prior in (embedded, sd):
        for module in (prior.text_encoder, prior.vae, prior.unet):
            assert not module.training
            assert not any(p.requires_grad for p in module.parameters())


def test_closed_vocabulary_rejects_unknown_words_and_empty_prompt(embedded, sd):
    with pytest.raises(ValueError, match="does not know: dog, jumping") as err:
        embedded.encode_text(["a frog", "a dog jumping"])
    message = str(err.value)
    assert "\n" not in message and "known words:" in message and "frog" in message
    assert "known prompts:" in message and "'a frog'" in message and "'a red cube'" in message
    with pytest.raises(ValueError, match="encode_unconditional"):
        embedded.encode_text([""])
    with pytest.raises(TypeError, match="list of strings"):
        embedded.encode_text("a frog")
    with pytest.raises(ValueError, match="longer than 12 tokens"):
        embedded.encode_text(["a frog, front view, a red cube, side view, a frog"])
    assert embedded.closed_vocabulary and not sd.closed_vocabulary
    assert sd.encode_text(["", "a dog jumping"]).shape == (2, 10, 16)


def test_bad_tensors_are_named(embedded):
    emb = embedded.encode_text(["a frog"])
    x = torch.zeros(1, 4, 16, 16)
    with pytest.raises(ValueError, match="noisy_latents"):
        embedded.predict_noise(torch.zeros(1, 3, 16, 16), torch.tensor([1]), emb)
    with pytest.raises(ValueError, match=r"t must be in \[0, 999\]"):
        embedded.predict_noise(x, torch.tensor([1000]), emb)
    with pytest.raises(TypeError, match="integer tensor"):
        embedded.predict_noise(x, torch.tensor([1.0]), emb)
    with pytest.raises(ValueError, match="text_embeddings"):
        embedded.predict_noise(x, torch.tensor([1]), torch.zeros(1, 12, 8))
    with pytest.raises(ValueError, match="rgb"):
        embedded.encode_image(torch.zeros(1, 62, 62, 3))
    with pytest.raises(ValueError, match="guidance scale"):
        embedded.predict_noise_cfg(x, torch.tensor([1]), emb, -1.0)


def test_folder_errors_name_the_missing_part(folders, tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_prior(tmp_path / "nowhere")
    cases = {
        "unet/config.json": "has no unet/config.json",
        "vae/diffusion_pytorch_model.safetensors": "has no vae weights",
        "tokenizer/tokenizer.json": "has no tokenizer/tokenizer.json",
        "scheduler/scheduler_config.json": "has no scheduler/scheduler_config.json",
    }
    for k, (missing, message) in enumerate(cases.items()):
        copy = shutil.copytree(folders["embedded"], tmp_path / f"copy{k}")
        (copy / missing).unlink()
        with pytest.raises(FileNotFoundError, match=message):
            load_prior(copy)
    copy = shutil.copytree(folders["embedded"], tmp_path / "bad_json")
    (copy / "unet" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="unet/config.json is not valid JSON"):
        load_prior(copy)
    record = json.loads((copy / "warpnerf_prior.json").read_text())
    shutil.copy(folders["embedded"] / "unet" / "config.json", copy / "unet" / "config.json")
    (copy / "warpnerf_prior.json").write_text(json.dumps({**record, "guidance_scale": None}))
    with pytest.raises(ValueError, match="guidance_scale"):
        load_prior(copy)
    monkeypatch.setattr(interface, "EMBEDDED_DIR", tmp_path / "embedded")
    with pytest.raises(FileNotFoundError, match="warpnerf train-prior"):
        load_prior(None)


def test_oracle_through_a_vae(embedded):
    oracle = OraclePrior.from_catalogue("a frog", n_views=2, spread=5.0, encode=embedded)
    assert oracle.candidates.shape == (2, 4, 16, 16)
    assert (oracle.latent_scale, oracle.image_size) == (4, 64)
    torch.testing.assert_close(oracle.alphas_cumprod, embedded.alphas_cumprod)
    x = oracle.candidates[:1]
    eps = oracle.predict_noise(x, torch.tensor([0]), oracle.encode_text(["a frog"]))
    assert eps.shape == x.shape and oracle.decode_latents(x).shape == (1, 64, 64, 3)
