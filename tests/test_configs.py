"""Configs as data (``warpnerf.configs``): every method x representation round trips through
config.json, errors name the field's path, the flat schema-1 layout migrates (the old run
folders of tests/golden/v1/runs included), and every field of every config class is documented
(the CLI's help is those doc lines)."""

from __future__ import annotations

import dataclasses
import json
import typing

import pytest
from golden import compare

from warpnerf import configs, methods, representations, runs, schema_v1
from warpnerf.cameras import CameraRanges
from warpnerf.field import FieldConfig
from warpnerf.fit import FitConfig
from warpnerf.generation import GenerateConfig
from warpnerf.methods import ShadingConfig
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.representations import GridConfig, NGPConfig
from warpnerf.size_hold import SizeHoldConfig
from warpnerf.tensorf import TensoRFFieldConfig

OLD_RUNS = compare.V1 / "runs"
#: Every registered method x representation.
PAIRS = [(m, r) for m in methods.CONFIGS for r in representations.CONFIGS]


def json_round_trip(config):
    return type(config).from_dict(json.loads(json.dumps(config.to_dict())))


@pytest.mark.parametrize(("method", "representation"), PAIRS)
def test_every_method_and_representation_round_trips_through_json(method, representation):
    config = GenerateConfig.defaults("a red cube", method, representation)
    data = config.to_dict()
    assert (data["schema"], data["kind"]) == (configs.SCHEMA_VERSION, "generate")
    assert data["method"]["kind"] == method and data["representation"]["kind"] == representation
    assert json_round_trip(config) == config
    # a value changed in every part survives too (the representation's first number)
    rep = config.representation
    name = next(f.name for f in dataclasses.fields(rep) if type(getattr(rep, f.name)) is float)
    value = 0.5 * getattr(rep, name) or 0.5  # within any range a positive default lies in
    changed = configs.replace_paths(
        config,
        {
            ("run", "seed"): 7,
            ("run", "cameras"): CameraRanges(distance=(2.1, 2.2)),
            ("schedule", "t_schedule"): "linear:0.5",
            ("regularisers", "lambda_opacity"): 0.3,
            ("prior", "path"): "/nowhere",
            ("method", "guidance"): 3.5,
            ("representation", name): value,
        },
    )
    back = json_round_trip(changed)
    assert back == changed and back != config
    assert back.run.cameras.distance == (2.1, 2.2)
    assert getattr(back.representation, name) == value


@pytest.mark.parametrize("representation", list(representations.CONFIGS))
def test_every_fit_round_trips_through_json(representation):
    config = FitConfig.defaults("frog", representation, {("steps",): 9, ("views",): 12})
    assert config.to_dict()["representation"]["kind"] == representation
    assert json_round_trip(config) == config
    assert runs.kind_of(json.loads(json.dumps(config.to_dict()))) == "fit"


def test_from_dict_errors_name_the_field_path():
    data = GenerateConfig.defaults("a red cube", "latent-nerf", "tensorf").to_dict()
    bad = json.loads(json.dumps(data))
    bad["method"]["hold"]["evry"] = 3
    with pytest.raises(configs.ConfigError, match=r"unknown field\(s\) \['evry'\]") as err:
        GenerateConfig.from_dict(bad)
    assert err.value.path == "method.hold"
    bad = json.loads(json.dumps(data))
    bad["representation"]["grid"]["resolution"] = 4
    with pytest.raises(configs.ConfigError, match="resolution must be in") as err:
        GenerateConfig.from_dict(bad)
    assert err.value.path == "representation.grid"
    bad = json.loads(json.dumps(data))
    bad["representation"]["kind"] = "mipnerf"
    with pytest.raises(configs.ConfigError, match="kind must be one of") as err:
        GenerateConfig.from_dict(bad)
    assert err.value.path == "representation"
    with pytest.raises(configs.ConfigError, match="must be a list"):
        GenerateConfig.from_dict({**data, "run": {**data["run"], "cameras": {"fovy": 45}}})


def test_replace_paths_sets_dependent_values_together():
    config = GenerateConfig.defaults("a red cube")
    shading = ("method", "shading")
    # each alone would break p_albedo + p_textureless <= 1 on the way; set together they do not
    both = {(*shading, "p_albedo"): 0.7, (*shading, "p_textureless"): 0.1}
    base = configs.replace_paths(config, {(*shading, "p_textureless"): 0.5})
    assert configs.replace_paths(base, both).method.shading == ShadingConfig(
        p_albedo=0.7, p_textureless=0.1
    )
    with pytest.raises(ValueError, match="p_albedo"):
        configs.replace_paths(base, {(*shading, "p_albedo"): 0.7})


# ---------------------------------------------------------------------------- schema 1


def _v1(name: str) -> dict:
    return json.loads((OLD_RUNS / name / "config.json").read_text())


def _leaves(data, prefix=()) -> dict:
    if isinstance(data, dict):
        out = {}
        for key, value in data.items():
            out.update(_leaves(value, (*prefix, key)))
        return out
    return {prefix: data}


def _new_path(key: tuple, method: str, backend: str) -> tuple | None:
    """Where a flat schema-1 key lives in schema 2 (None: the old run did not use it). Written
    from the old ``GenerateConfig``'s field docs, independently of ``schema_v1``."""
    head, rest = key[0], key[1:]
    dream, latent = method == "dreamfusion", method == "latent-nerf"
    simple = {"prompt": ("prompt",), "method": ("method", "kind"), "prior": ("prior", "path"),
              "backend": ("representation", "kind"), "guidance_scale": ("method", "guidance"),
              "perp_neg": ("method", "perp_neg"), "lr": ("representation", "lr"),
              "lr_mlp": ("representation", "lr_mlp")}  # fmt: skip
    if head in simple:
        return simple[head]
    if head in ("steps", "seed", "batch", "lr_decay", "checkpoint_every", "log_every", "cameras"):
        return ("run", head, *rest)
    if head in ("t_min", "t_schedule", "weighting"):
        return ("schedule", head)
    if head in ("lambda_opacity", "lambda_entropy", "entropy_ramp"):
        return ("regularisers", head)
    if head in ("resolution", "lambda_orientation", "shading"):
        return ("method", head, *rest) if dream else None
    if head in ("latent_opacity_gain", "latent_background", "size_hold", "hold", "encoded_from"):
        return ("method", head, *rest) if latent else None
    if head.startswith("grid_"):
        return ("representation", "grid", head[5:]) if backend != "nerfacto" else None
    if head in ("lambda_interlevel", "lambda_distortion"):
        return ("representation", head) if backend == "nerfacto" else None
    if head in ("lambda_tv", "lambda_l1"):
        return ("representation", head) if backend == "tensorf" else None
    if head == "render":
        return ("representation", "render", *rest)
    if rest[:1] in (("head",), ("latent_channels",)):
        return None  # the head is the method's now
    if head == "field":
        return ("representation", "field", *rest) if backend != "tensorf" else None
    if head == "tensorf":
        return ("representation", "field", *rest) if backend == "tensorf" else None
    if head == "proposal":
        return ("representation", "proposal", *rest) if backend == "nerfacto" else None
    raise AssertionError(f"a schema-1 key this test does not know: {key}")


@pytest.mark.parametrize("name", ["latent-nerf-ngp", "dreamfusion-tensorf"])
def test_an_old_run_folder_migrates_every_value_it_holds(name):
    old = _v1(name)
    config = runs.read_config(OLD_RUNS / name)
    new = _leaves(config.to_dict())
    checked = 0
    for key, value in _leaves(old).items():
        path = _new_path(key, old["method"], old["backend"])
        if path is not None:
            assert new[path] == value, (key, path)
            checked += 1
    assert checked >= 40
    assert json_round_trip(config) == config  # migrated once, then written in schema 2


def test_the_old_run_folders_hold_the_runs_they_were():
    """A few values by hand: what the recorder (tests/golden/record_v1.py) configured."""
    latent = runs.read_config(OLD_RUNS / "latent-nerf-ngp")
    assert not latent.run.early_stop  # there was no early stop then
    assert (latent.prompt, latent.method.kind, latent.representation.kind) == (
        "a frog", "latent-nerf", "ngp")  # fmt: skip
    assert latent.representation.field.encoding == HashGridConfig(
        num_levels=4, log2_hashmap_size=10, base_resolution=8, max_resolution=32
    )
    assert (latent.representation.field.hidden, latent.representation.grid.resolution) == (16, 16)
    dream = runs.read_config(OLD_RUNS / "dreamfusion-tensorf")
    assert dream.representation.field == TensoRFFieldConfig(
        resolution=16, density_rank=2, appearance_rank=4, appearance_dim=8
    )
    assert (dream.run.steps, dream.run.batch, dream.method.resolution) == (6, 1, 16)


def test_keys_missing_from_old_files_take_the_values_those_runs_had():
    old = _v1("latent-nerf-ngp")
    for key in ("backend", "latent_opacity_gain", "latent_background", "entropy_ramp",
                "size_hold", "encoded_from"):  # fmt: skip
        old.pop(key)
    old["hold"].pop("warmup")
    old["hold"].pop("guidance")
    config = GenerateConfig.from_dict(old)
    assert config.representation.kind == "ngp"  # before backends, every run was a hash grid
    method = config.method
    assert (method.latent_opacity_gain, method.latent_background) == (1.0, "white")  # linear
    assert method.size_hold is False and config.regularisers.entropy_ramp == 0.0
    assert (method.hold.warmup, method.hold.guidance) == (0, None)  # the first holds' options
    dream = _v1("dreamfusion-tensorf")
    dream["tensorf"].pop("blob_outer_slope")
    assert GenerateConfig.from_dict(dream).representation.field.blob_outer_slope == 1.0
    assert GenerateConfig.from_dict({"prompt": "a frog"}).method.kind == "dreamfusion"


def test_a_schema_1_dict_with_an_unknown_key_is_refused():
    with pytest.raises(configs.ConfigError, match="unknown field"):
        schema_v1.generation({**_v1("latent-nerf-ngp"), "lambda_sparsity": 1.0})


def test_old_fit_folders_migrate():
    """A flat fit config.json as the old ``FitConfig.to_dict`` wrote it (no backend: ngp)."""
    render = dataclasses.asdict(NGPConfig().render)
    field = {**dataclasses.asdict(FieldConfig(hidden=32)), "head": "albedo", "latent_channels": 4}
    old = {"scene_id": "cube", "steps": 80, "seed": 1, "views": 16, "batch": 4,
           "rays_per_step": 1024, "resolution": 32, "lr": 3e-2, "lr_mlp": 1e-2,
           "lambda_opacity": 0.0, "grid_resolution": 32, "grid_warmup": 256, "grid_every": 8,
           "checkpoint_every": 20, "log_every": 10, "field": field, "render": render,
           "tensorf": None, "proposal": None, "lambda_interlevel": 1.0}  # fmt: skip
    assert runs.kind_of(old) == "fit"
    config = FitConfig.from_dict(json.loads(json.dumps(old)))
    rep = NGPConfig(field=FieldConfig(hidden=32), grid=GridConfig(32, 256, 8), lr=3e-2,
                    lr_mlp=1e-2)  # fmt: skip
    assert config == FitConfig("cube", representation=rep, steps=80, seed=1, views=16, batch=4,
                               rays_per_step=1024, resolution=32, checkpoint_every=20)  # fmt: skip


# -------------------------------------------------------------------------- field docs


def config_classes() -> list[type]:
    """Every config class a run's config.json can hold (found by walking the type hints)."""
    seen: list[type] = []

    def walk(hint) -> None:
        if configs.is_config(hint) and hint not in seen:
            seen.append(hint)
            for f in dataclasses.fields(hint):
                walk(typing.get_type_hints(hint)[f.name])
        for arg in typing.get_args(hint):
            walk(arg)

    walk(GenerateConfig)
    walk(FitConfig)
    return seen


@pytest.mark.parametrize(
    "cls",
    config_classes(),
    ids=lambda c: c.__name__,
)
def test_every_field_of_every_config_class_has_a_doc_line(cls):
    docs = configs.field_docs(cls)
    missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name, "").strip()]
    assert not missing, f"{cls.__module__}.{cls.__name__}: no doc line under {missing}"


def test_the_walk_finds_the_nested_configs():
    found = set(config_classes())
    assert {
        ShadingConfig,
        SizeHoldConfig,
        HashGridConfig,
        TensoRFFieldConfig,
        CameraRanges,
    } <= found
    assert len(found) >= 18


def test_field_docs_reads_the_string_under_each_field():
    @dataclasses.dataclass(frozen=True)
    class Example:
        documented: int = 1
        """The first line.

        More."""
        plain: int = 2
        after: int = 3
        """Belongs to ``after``, not to ``plain``."""

    docs = configs.field_docs(Example)
    assert docs == {"documented": "The first line.\n\nMore.", "after": docs["after"]}
    assert docs["after"].startswith("Belongs to")


@pytest.mark.parametrize("path", [("run", "stepz"), ("method", "size_hold")])
def test_an_override_of_a_field_that_does_not_exist_names_it(path):
    with pytest.raises(configs.ConfigError, match=".".join(path)):
        GenerateConfig.defaults("a red cube", "dreamfusion", "ngp", {path: 1})


def test_a_schema_2_file_keeps_its_stop_off_and_loses_the_render_size():
    """Schema 2 compared renders to stop (``run.stop.side``, off by default): such a file loads
    with the stop as it was, and without the size of renders no longer made."""
    from warpnerf.generation import GenerateConfig

    data = GenerateConfig(prompt="a red cube").to_dict()
    data["schema"] = 2
    data["run"]["stop"] = {**data["run"]["stop"], "side": 32}
    del data["run"]["stop"]["window"]
    loaded = GenerateConfig.from_dict(data)
    assert loaded.run.early_stop and loaded.run.stop.window == 200  # as the file says / default
    del data["run"]["early_stop"]
    assert not GenerateConfig.from_dict(data).run.early_stop  # absent: the runs of that time
    assert GenerateConfig.from_dict(loaded.to_dict()) == loaded  # written in schema 3 from then
