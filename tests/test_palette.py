"""The built-in palette encoder: colour words and synonyms, the colourless negatives, unknown words, pixels."""

from __future__ import annotations

import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.models import relevancy as rel
from langsurf.models.palette import VOCABULARY, PaletteEncoder

CATEGORIES = ("red", "green", "blue", "yellow", "orange", "purple", "cyan", "pink", "white", "black", "brown", "grey")


@pytest.fixture(scope="module")
def enc() -> PaletteEncoder:
    return PaletteEncoder()


def _top(enc: PaletteEncoder, v: np.ndarray) -> str:
    return enc.names[int(np.argmax(v))]


def test_vocabulary_holds_the_synthetic_categories(enc: PaletteEncoder) -> None:
    assert set(CATEGORIES) <= set(enc.names) and enc.dim == len(VOCABULARY) > len(CATEGORIES)


@pytest.mark.parametrize(
    "text, name",
    [("red", "red"), ("the yellow one", "yellow"), ("dark blue", "blue"), ("crimson", "red"), ("gray", "grey"),
     ("grey", "grey"), ("violet", "purple"), ("Navy", "blue"), ("a pink ball", "pink"), ("light green", "green"),
     ("reds", "red"), ("beige wall", "beige")],
)
def test_text_maps_onto_the_vocabulary(enc: PaletteEncoder, text: str, name: str) -> None:
    q = enc.encode_text(text)
    assert q.shape == (enc.dim,) and q.dtype == np.float32
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6) and (q >= 0).all()
    assert _top(enc, q) == name


def test_synonyms_and_spelling_agree(enc: PaletteEncoder) -> None:
    np.testing.assert_allclose(enc.encode_text("gray"), enc.encode_text("grey"))
    assert enc.encode_text("red") @ enc.encode_text("crimson") > 0.99


def test_negatives_are_the_uniform_distribution(enc: PaletteEncoder) -> None:
    negs = rel.negative_embeddings(enc)
    np.testing.assert_allclose(negs, np.full((4, enc.dim), 1 / np.sqrt(enc.dim)), rtol=1e-6)
    np.testing.assert_allclose(enc.encode_text("the object"), negs[0])


def test_unknown_text_is_refused_with_the_known_words(enc: PaletteEncoder) -> None:
    for text in ("teapot", "the dark one", "", "the", "teapot object"):
        with pytest.raises(LangsurfError, match="knows only colour words.*red, green, blue"):
            enc.encode_text(text)


def _linear_shade(rgb: tuple[int, int, int], factor: float) -> np.ndarray:
    linear = (np.asarray(rgb) / 255.0) ** 2.2 * factor
    return np.round(255 * linear ** (1 / 2.2)).astype(np.uint8)


@pytest.mark.parametrize("name", [c for c in CATEGORIES if c not in ("white", "black", "grey")])
@pytest.mark.parametrize("shade", [1.0, 0.62])
def test_pixels_of_named_colours_are_assigned_to_their_name(enc: PaletteEncoder, name: str, shade: float) -> None:
    # base colours other than the prototypes: the synthetic scenes' sRGB values
    synth = {"red": (215, 35, 35), "green": (45, 165, 60), "blue": (40, 75, 215), "yellow": (240, 215, 45),
             "orange": (245, 135, 25), "purple": (135, 55, 175), "cyan": (45, 200, 215), "pink": (240, 140, 190),
             "brown": (110, 65, 30)}
    img = np.broadcast_to(_linear_shade(synth[name], shade), (6, 8, 3)).copy()
    f = enc.encode_image(img)
    assert f.shape == (enc.dim, 6, 8) and f.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f, axis=0), 1.0, rtol=1e-5)
    assert _top(enc, f[:, 3, 4]) == name


def test_relevancy_separates_colours(enc: PaletteEncoder) -> None:
    """Each colour's relevancy is ~1 on its own pixels and low on every other colour and on a grey floor."""
    colours = {"red": (215, 35, 35), "blue": (40, 75, 215), "purple": (135, 55, 175), "pink": (240, 140, 190),
               "orange": (245, 135, 25), "yellow": (240, 215, 45)}
    img = np.zeros((4, 4 * (len(colours) + 1), 3), np.uint8)
    img[:, -4:] = (170, 160, 148)  # warm grey
    for k, rgb in enumerate(colours.values()):
        img[:, 4 * k : 4 * k + 4] = rgb
    f = enc.encode_image(img)[:, 2, 2::4].T  # one pixel per patch [P, D]
    negs = rel.negative_embeddings(enc)
    for k, name in enumerate(colours):
        r = rel.relevancy(f, enc.encode_text(name), negs)
        assert r[k] > 0.95
        assert np.delete(r, k).max() < 0.3, (name, r)


def test_large_images_are_encoded_at_max_size(enc: PaletteEncoder) -> None:
    img = np.zeros((600, 800, 3), np.uint8)
    img[:, :400] = (215, 35, 35)
    img[:, 400:] = (40, 75, 215)
    f = enc.encode_image(img)
    assert f.shape == (enc.dim, 300, 400)  # longest side max_size = 400; extract-hcam upsamples
    assert _top(enc, f[:, 150, 100]) == "red" and _top(enc, f[:, 150, 300]) == "blue"


def _scene(floor_rgb: tuple[int, int, int], patches: dict[str, tuple[tuple[int, int, int], float]], seed: int = 0) -> np.ndarray:
    """A 60 x (20 * patches) image: a noise-textured floor of `floor_rgb` in full light, and per patch a 20x20
    square (rows 20-40) of an sRGB colour under a linear-light factor."""
    rng = np.random.default_rng(seed)
    w = 20 * len(patches) + 20
    img = (np.asarray(floor_rgb, np.float64) * (1 + rng.normal(0, 0.08, (60, w, 1)))).clip(0, 255)
    for k, (rgb, shade) in enumerate(patches.values()):
        img[20:40, 10 + 20 * k : 30 + 20 * k] = _linear_shade(rgb, shade)
    return img.astype(np.uint8)


@pytest.mark.parametrize("name", ["red", "orange", "yellow", "green", "blue", "purple", "cyan", "pink"])
def test_one_colour_under_three_shading_levels_gets_one_name(enc: PaletteEncoder, name: str) -> None:
    """A box whose lit top, side and shadowed face get 1, 0.4 and 0.2 of the light, on a dark grey floor: every
    face gets the box's name (the former model called shaded yellow olive, shaded orange and red brown)."""
    rgb = {"red": (215, 35, 35), "orange": (245, 135, 25), "yellow": (240, 215, 45), "green": (45, 165, 60),
           "blue": (40, 75, 215), "purple": (135, 55, 175), "cyan": (45, 200, 215), "pink": (240, 140, 190)}[name]
    img = _scene((75, 75, 75), {f"{name} {s}": (rgb, s) for s in (1.0, 0.4, 0.2)})
    f = enc.encode_image(img)
    assert [_top(enc, f[:, 30, 20 + 20 * k]) for k in range(3)] == [name] * 3


def test_black_white_and_grey_are_relative_to_the_scene(enc: PaletteEncoder) -> None:
    """In a dark grey room a black object is the one darker than the floor, and a white object's shadowed face
    (0.3 of the light) is still white; in a light room the floor is not black."""
    dark = _scene((70, 70, 72), {"black": ((28, 28, 30), 1.0), "white": ((235, 235, 232), 1.0), "white shadow": ((235, 235, 232), 0.3)})
    f = enc.encode_image(dark)
    assert [_top(enc, f[:, 30, x]) for x in (20, 40, 60)] == ["black", "white", "white"]
    assert _top(enc, f[:, 5, 40]) == "grey"
    light = _scene((200, 198, 195), {"black": ((28, 28, 30), 0.62), "grey": ((128, 128, 128), 1.0)})
    f = enc.encode_image(light)
    assert [_top(enc, f[:, 30, x]) for x in (20, 40)] == ["black", "grey"]
    assert _top(enc, f[:, 5, 40]) in ("grey", "white")
