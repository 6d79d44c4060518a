"""The catalogue loader, its validation messages, the package data and the view-word rule."""

import copy
import json
import math
from pathlib import Path

import pytest

from warpnerf.catalogue import (
    PART_TYPES,
    VIEW_WORDS,
    default_path,
    load_catalogue,
    parse_scene,
    prompt_with_view,
    view_word,
)

SHARED_SCENES = Path(__file__).resolve().parents[1] / ".." / "shared" / "benchmark" / "scenes.json"


def _raw() -> dict:
    return json.loads(default_path().read_text(encoding="utf-8"))


def test_package_copy_equals_shared_reference():
    if not SHARED_SCENES.exists():
        pytest.skip("no shared/benchmark/scenes.json next to the repository")
    assert default_path().read_bytes() == SHARED_SCENES.read_bytes()


def test_default_catalogue_loads_and_looks_up():
    cat = load_catalogue()
    assert cat.ids == (
        "cube", "sphere", "cylinder", "cone", "torus",
        "pineapple", "frog", "banana", "castle", "bluejay",
    )  # fmt: skip
    assert len(cat) == 10 and cat.background == (1.0, 1.0, 1.0)
    frog = cat.scene("frog")
    assert frog.prompt == "a frog" and not frog.symmetric and len(frog.parts) == 8
    assert cat.by_prompt("A   Frog ") is frog
    assert cat.by_prompt("a toad") is None
    with pytest.raises(KeyError, match="known ids"):
        cat.scene("toad")
    pine = cat.scene("pineapple").parts[0]
    assert pine.type == "ellipsoid" and pine.params["radii"] == (0.38, 0.38, 0.5)
    assert pine.pattern.kind == "crosshatch" and pine.pattern.n == 8
    assert pine.center == (0.0, 0.0, -0.15)
    assert set(cat.pattern_doc) == {"crosshatch"} and set(cat.primitives_doc) == set(PART_TYPES)


def test_part_packing_layout():
    cat = load_catalogue()
    cone = cat.scene("cone").parts[0]
    assert cone.packed() == (PART_TYPES.index("roundcone"), (0, 0, -0.5), (0, 0, 0.55), (0.5, 0.02))
    box = cat.scene("cube").parts[0]
    assert box.packed() == (PART_TYPES.index("box"), (0, 0, 0), (0.45, 0.45, 0.45), (0.02, 0.0))
    torus = cat.scene("torus").parts[0]
    assert torus.packed() == (PART_TYPES.index("torus"), (0, 0, 0), (0, 0, 0), (0.45, 0.18))
    leg = cat.scene("castle").parts[1]
    assert leg.center == pytest.approx((0.42, 0.42, -0.165))


def _mutate(raw: dict, scene: int, part: int | None, key: str, value) -> dict:
    raw = copy.deepcopy(raw)
    target = raw["scenes"][scene] if part is None else raw["scenes"][scene]["parts"][part]
    if value is _DELETE:
        del target[key]
    else:
        target[key] = value
    return raw


_DELETE = object()

# (scene index, part index, key, value, words the message must contain)
BAD_CASES = [
    (6, 2, "type", "cone", ["'frog'", "part 2", "'type'"]),
    (6, 3, "radius", _DELETE, ["'frog'", "part 3", "missing", "'radius'"]),
    (8, 0, "half", [0.4, 0.4], ["'castle'", "part 0", "'half'", "3 numbers"]),
    (1, 0, "center", [0, 0, 0, 0], ["'sphere'", "part 0", "'center'"]),
    (
        5,
        0,
        "pattern",
        {"kind": "stripes", "n": 8, "frequency": 1.0, "amplitude": 0.5},
        ["'pineapple'", "part 0", "'pattern'", "'kind'"],
    ),
    (
        5,
        0,
        "pattern",
        {"kind": "crosshatch", "n": 8, "frequency": 1.0},
        ["'pineapple'", "part 0", "'pattern'", "'amplitude'"],
    ),
    (
        5,
        0,
        "pattern",
        {"kind": "crosshatch", "n": 2.5, "frequency": 1.0, "amplitude": 0.5},
        ["'pineapple'", "part 0", "'n'"],
    ),
    (1, 0, "radius", -0.5, ["'sphere'", "part 0", "'radius'", "> 0"]),
    (1, 0, "radius", True, ["'sphere'", "part 0", "'radius'", "number"]),
    (1, 0, "color", [1.5, 0, 0], ["'sphere'", "part 0", "'color'"]),
    (1, 0, "colour", [1, 0, 0], ["'sphere'", "part 0", "unknown field 'colour'"]),
    (0, 0, "rounding", 0.5, ["'cube'", "part 0", "'rounding'"]),
    (3, 0, "ra", 2.0, ["'cone'", "part 0", "|ra - rb|"]),
    (2, 0, "b", [0, 0, -0.5], ["'cylinder'", "part 0", "'b'"]),
    (7, None, "symmetric", "no", ["'banana'", "'symmetric'"]),
    (7, None, "parts", [], ["'banana'", "'parts'"]),
    (7, None, "prompt", _DELETE, ["'banana'", "'prompt'"]),
    (4, None, "id", "cube", ["'cube'", "duplicate id"]),
]


@pytest.mark.parametrize("scene, part, key, value, words", BAD_CASES)
def test_loader_rejects_bad_scenes(tmp_path, scene, part, key, value, words):
    path = tmp_path / "scenes.json"
    path.write_text(json.dumps(_mutate(_raw(), scene, part, key, value)), encoding="utf-8")
    with pytest.raises(ValueError) as info:
        load_catalogue(path)
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_loader_rejects_broken_files(tmp_path):
    path = tmp_path / "scenes.json"
    path.write_text("{ not json", encoding="utf-8")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_catalogue(path)
    path.write_text(json.dumps({"version": 2, "scenes": []}), encoding="utf-8")
    with pytest.raises(ValueError, match="'version'"):
        load_catalogue(path)
    path.write_text(json.dumps({"version": 1, "scenes": [{"prompt": "x"}]}), encoding="utf-8")
    with pytest.raises(ValueError, match=r"scene #0: field 'id'"):
        load_catalogue(path)


def test_parse_scene_builds_custom_scenes():
    scene = parse_scene({
        "id": "pill", "prompt": "a pill", "group": "test", "symmetric": True,
        "parts": [{"type": "capsule", "a": [0, 0, -0.2], "b": [0, 0, 0.2], "radius": 0.1,
                   "color": [1, 1, 1]}],
    })  # fmt: skip
    assert scene.parts[0].center == (0.0, 0.0, 0.0)
    assert scene.bounding_radius == pytest.approx(0.3)


@pytest.mark.parametrize(
    "az, el, word",
    [
        (0, 15, "front"), (45, 15, "front"), (-45, 15, "front"), (45.001, 0, "side"),
        (-45.001, 0, "side"), (90, 0, "side"), (135, 0, "back"), (-135, 0, "back"),
        (134.999, 0, "side"), (180, 0, "back"), (-180, 0, "back"), (315, 15, "front"),
        (225, 15, "back"), (405, 0, "front"), (-270, 0, "side"),
        (0, 60, "front"), (180, 60, "back"), (0, 60.001, "top"), (135, 80, "top"),
        (0, -10, "front"),
    ],
)  # fmt: skip
def test_view_word_boundaries(az, el, word):
    assert view_word(az, el) == word


def test_view_word_rejects_nan_and_prompt_with_view():
    with pytest.raises(ValueError, match="finite"):
        view_word(math.nan, 0.0)
    assert prompt_with_view("a frog", "back") == "a frog, back view"
    assert [prompt_with_view("x", w) for w in VIEW_WORDS][-1] == "x, top view"
    with pytest.raises(ValueError, match="word must be one of"):
        prompt_with_view("a frog", "below")
