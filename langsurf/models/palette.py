"""The built-in offline encoder "palette": features are soft assignments over a vocabulary of named colours.

It needs no weights, so the whole pipeline runs offline, and it is honest about what it knows: colour words.

Image side: the colour of a surface, not of its brightness. Shading multiplies a surface's linear RGB by one
factor, so its chroma (CIELAB a*, b* of the colour brought to a fixed luminance) does not change; each pixel's
chroma is compared with chroma prototypes of every name (the colour and its darker and lighter shades at the
same a*, b*). Lightness only separates names of one chroma, and loosely: a chromatic name accepts any luminance
from SHADING[0] to SHADING[1] times its own (a red face in shadow stays red; orange turns brown only when it
is darker than shadow explains), while black, grey and white are told apart by luminance relative to the
scene (half-way between absolute and relative to the image's median, NEUTRAL_BANDS), so that a black object
is darker than the dark grey floor around it and a white one lighter. A softmax of the negative distance over
prototypes, summed per name, gives a distribution p over the K names. Why this and not a learnt model: it has
no weights and three constants, its failure cases can be read off (black paint beside a floor in shadow:
bench/hcam.py --preset hard), and a chroma that ignores shading is what both the renderer's shading and a
real camera's obey. Text side: colour words (and synonyms, with "dark"/"light" modifiers) are turned into
linear RGB colours and assigned in exactly the same way, so image and text share one space.

The feature is p / |p|: non-negative, so the colourless query (uniform distribution, the relevancy's canonical
negatives) sits at cos = 1/sqrt(K) (0.26 for K = 15) from any sharp colour, while a sharp colour scores cos ~1
against its own name and only the small soft-assignment leak against a neighbour (blue vs purple ~0.05). The
LERF relevancy sigmoid(10 (cos q - cos neg)) is then ~1 on the named colour and ~0.1 elsewhere. (sqrt(p), the
Hellinger embedding, was tried first: it magnifies a 2% leak to cos 0.14 and put "purple" at 0.5 relevancy on
blue objects. Subtracting the mean instead would send the uniform distribution to the zero vector.)
"""

from __future__ import annotations

import re

import numpy as np
from scipy.ndimage import gaussian_filter
from skimage.color import lab2rgb, rgb2lab

from langsurf.errors import LangsurfError
from langsurf.models.base import fit_within

# name -> sRGB of its prototype. The first twelve are the object categories of the synthetic scenes; the rest
# are common floor/wall colours so that a beige wall does not have to be called white or orange.
VOCABULARY: dict[str, tuple[int, int, int]] = {
    "red": (220, 30, 30),
    "green": (40, 170, 50),
    "blue": (35, 70, 220),
    "yellow": (245, 220, 40),
    "orange": (250, 135, 20),
    "purple": (130, 50, 170),
    "cyan": (40, 210, 220),
    "pink": (245, 140, 190),
    "white": (245, 245, 245),
    "black": (20, 20, 20),
    "brown": (120, 70, 35),
    "grey": (128, 128, 128),
    "beige": (225, 205, 165),
    "tan": (190, 150, 100),
    "olive": (120, 120, 40),
}
ACHROMATIC = ("white", "black", "grey")  # named by lightness relative to the scene, not by their own luminance
SHADE_LIGHTNESS = (-25.0, 0.0, 20.0)  # L* offsets (a*, b* kept) of the chroma prototypes: a paint's darker and
# lighter shades, which the chroma of the colour itself does not quite cover (a dark blue drifts towards purple)
SHADING = (0.12, 1.3)  # light, relative to full light, under which a chromatic colour keeps its name
# log2-luminance bands of the neutral names on the scene-relative lightness (see PaletteEncoder.assign)
NEUTRAL_BANDS: dict[str, tuple[float, float]] = {"black": (-np.inf, -5.1), "grey": (-5.1, -1.6), "white": (-1.6, np.inf)}
REFERENCE_Y = 0.2  # luminance of a typical scene (mid grey): a scene this bright keeps absolute lightness
CHROMA_Y = 0.2  # chroma is measured at this luminance
DARK_Y = 0.004  # chroma fades out below about this luminance (8-bit noise dominates the hue there)
_Y_OF_RGB = (0.2126, 0.7152, 0.0722)
_XYZ_OF_RGB = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
_WHITE = np.array([0.95047, 1.0, 1.08883])

# word -> (vocabulary name, modifier or None)
SYNONYMS: dict[str, tuple[str, str | None]] = {
    "gray": ("grey", None), "silver": ("grey", "light"), "charcoal": ("grey", "dark"),
    "crimson": ("red", None), "scarlet": ("red", None), "ruby": ("red", None), "maroon": ("red", "dark"),
    "burgundy": ("red", "dark"), "cherry": ("red", None),
    "navy": ("blue", "dark"), "azure": ("blue", "light"), "cobalt": ("blue", None), "indigo": ("blue", "dark"),
    "turquoise": ("cyan", None), "aqua": ("cyan", None), "teal": ("cyan", "dark"),
    "lime": ("green", "light"), "emerald": ("green", None), "forest": ("green", "dark"),
    "gold": ("yellow", None), "golden": ("yellow", None), "lemon": ("yellow", None),
    "amber": ("orange", None), "tangerine": ("orange", None),
    "violet": ("purple", None), "lilac": ("purple", "light"), "lavender": ("purple", "light"),
    "magenta": ("purple", "light"), "plum": ("purple", "dark"),
    "rose": ("pink", None), "fuchsia": ("pink", None), "salmon": ("pink", None),
    "ivory": ("white", None), "snow": ("white", None), "ebony": ("black", None), "jet": ("black", None),
    "chocolate": ("brown", None), "coffee": ("brown", None), "wooden": ("brown", None), "wood": ("brown", None),
    "cream": ("beige", None), "sand": ("beige", None), "khaki": ("tan", None),
}
MODIFIERS: dict[str, str] = {
    "dark": "dark", "deep": "dark", "darker": "dark",
    "light": "light", "pale": "light", "lighter": "light", "pastel": "light",
    "bright": "bright", "vivid": "bright",
}
# Words with no colour that stand for "anything": they embed as the uniform distribution.
COLOURLESS = ("object", "objects", "thing", "things", "stuff", "texture", "textures")
ARTICLES = ("a", "an", "the", "some", "any")

_PLURAL = re.compile(r"(ish|s)$")


class PaletteEncoder:
    """DenseEncoder over the named colours of VOCABULARY (D = len(VOCABULARY))."""

    def __init__(
        self, temperature: float = 6.0, lightness_weight: float = 12.0, shading: tuple[float, float] = SHADING,
        blur_sigma: float = 1.0, max_size: int = 400,
    ) -> None:
        """temperature: chroma distance scale of the softmax (a*, b* units; smaller = sharper);
        lightness_weight: a*, b* units per factor 2 of luminance outside a name's lightness band;
        shading: the range of light, relative to full light, that a chromatic colour is still named under
        (a red face in shadow is red, not brown);
        blur_sigma: pixels of Gaussian blur before assignment (averages texture and noise);
        max_size: larger images are encoded downscaled to this longest side (features [K, h, w] are then
        coarser than the image; extract-hcam upsamples them), which keeps the time per image constant."""
        self.name = "palette"
        self.names = tuple(VOCABULARY)
        self.dim = len(self.names)
        self.temperature = temperature
        self.lightness_weight = lightness_weight
        self.shading = shading
        self.blur_sigma = blur_sigma
        self.max_size = max_size
        linear = srgb_to_linear(np.asarray(list(VOCABULARY.values()), np.float64) / 255.0)  # [K, 3]
        self._linear = dict(zip(self.names, linear))
        chroma, owner = [], []
        for k, name in enumerate(self.names):
            lab = rgb2lab(np.asarray(VOCABULARY[name], np.float64)[None, None] / 255.0)[0, 0]
            for dl in (0.0,) if name in ACHROMATIC else SHADE_LIGHTNESS:
                shade = np.clip(lab2rgb(np.array([[[np.clip(lab[0] + dl, 5.0, 98.0), lab[1], lab[2]]]]))[0, 0], 1e-3, 1.0)
                chroma.append(_chroma(srgb_to_linear(shade)))
                owner.append(k)
        self._chroma = np.asarray(chroma, np.float32)  # [P, 2] chroma prototypes, grouped by name
        self._owner = np.asarray(owner)  # [P] name of each prototype
        self._sum_by_name = (self._owner[:, None] == np.arange(self.dim)[None]).astype(np.float32)  # [P, K]
        log_y = np.log2(luminance(linear))  # [K]
        lo, hi = np.log2(shading)
        neutral = np.array([n in ACHROMATIC for n in self.names])
        # lightness bands [K] in log2 luminance: chromatic names around their own luminance under the shading
        # range; black, grey, white by NEUTRAL_BANDS on the scene-relative lightness
        self._band_lo = np.where(neutral, -np.inf, log_y + lo).astype(np.float32)
        self._band_hi = np.where(neutral, np.inf, log_y + hi).astype(np.float32)
        for name, (a, b) in NEUTRAL_BANDS.items():
            k = self.names.index(name)
            self._band_lo[k], self._band_hi[k] = a, b
        self._neutral = neutral

    def options(self) -> dict[str, object]:
        return {"temperature": self.temperature, "lightness_weight": self.lightness_weight, "shading": list(self.shading),
                "blur_sigma": self.blur_sigma, "max_size": self.max_size, "model": "chroma+relative-lightness"}

    def assign(
        self,
        linear: np.ndarray,  # [..., 3] linear RGB in [0, 1]
        reference: float = REFERENCE_Y,  # the scene's typical luminance (the median of an image)
    ) -> np.ndarray:
        """[..., K] float32 distribution over the vocabulary's names.

        Chroma (a*, b* of the colour brought to a fixed luminance) does not change under shading; lightness
        only tells names of one chroma apart (orange / brown, yellow / olive, black / grey / white). A chromatic
        name accepts any luminance from shading[0] to shading[1] times its own; black, grey and white are
        judged on log2 luminance taken half-way relative to the scene (`reference`), so that a black object is
        the one darker than the dark floor around it, while a light room still does not make its floor black.
        """
        x = np.asarray(linear, dtype=np.float32).reshape(-1, 3)
        y = np.maximum(luminance(x), np.float32(1e-4))  # [N]
        ab = _chroma(x) * (y / (y + np.float32(DARK_Y)))[:, None]  # [N, 2]; hue is noise on nearly black pixels
        log_y = np.log2(y)
        relative = log_y - np.float32(0.5 * (np.log2(max(reference, 1e-4)) - np.log2(REFERENCE_Y)))
        light = np.where(self._neutral[None], relative[:, None], log_y[:, None])  # [N, K]
        outside = np.maximum(self._band_lo[None] - light, 0) + np.maximum(light - self._band_hi[None], 0)
        sq = (ab[:, :1] - self._chroma[:, 0]) ** 2  # [N, P]
        sq += (ab[:, 1:] - self._chroma[:, 1]) ** 2
        sq += ((np.float32(self.lightness_weight) * outside) ** 2)[:, self._owner]
        dist = np.sqrt(sq, out=sq)
        w = np.exp((dist.min(axis=1, keepdims=True) - dist) / np.float32(self.temperature), out=dist)
        p = w @ self._sum_by_name  # [N, K]
        p /= p.sum(axis=1, keepdims=True)
        return p.astype(np.float32).reshape(np.shape(linear)[:-1] + (self.dim,))

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """image [H, W, 3] uint8 RGB -> features [K, h, w] float32, the per-pixel name distribution, L2-normalised
        (h, w = H, W up to max_size)."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an [H, W, 3] RGB image, got shape {image.shape}")
        image = fit_within(image, self.max_size)
        linear = linear_image(image)
        if self.blur_sigma > 0:
            linear = gaussian_filter(linear, sigma=(self.blur_sigma, self.blur_sigma, 0))
        p = self.assign(linear, scene_reference(linear))
        f = p / np.linalg.norm(p, axis=-1, keepdims=True)
        return f.astype(np.float32).transpose(2, 0, 1).copy()

    def encode_text(self, text: str) -> np.ndarray:
        """Colour words of `text` -> [K] float32 L2-normalised distribution; "object"/"things"/... -> uniform."""
        words = re.findall(r"[a-z]+", text.lower())
        dists: list[np.ndarray] = []
        modifier: str | None = None
        for word in words:
            if word in MODIFIERS:
                modifier = MODIFIERS[word]
                continue
            colour = self._colour_of(word)
            if colour is None:
                continue
            name, own_modifier = colour
            dists.append(self.assign(_modify(self._linear[name], modifier or own_modifier)))
            modifier = None
        if not dists:
            content = [w for w in words if w not in ARTICLES]
            if content and all(w in COLOURLESS for w in content):
                return np.full(self.dim, 1.0 / np.sqrt(self.dim), dtype=np.float32)
            raise LangsurfError(
                f"the built-in palette encoder knows only colour words and cannot embed {text!r}; "
                f"use a colour ({', '.join(self.names)}, or a synonym such as crimson, navy, gray) "
                "or a real model (--encoder onnx:DIR, see `langsurf models`)"
            )
        q = np.mean(dists, axis=0)
        return (q / np.linalg.norm(q)).astype(np.float32)

    def _colour_of(self, word: str) -> tuple[str, str | None] | None:
        for candidate in (word, _PLURAL.sub("", word)):
            if candidate in VOCABULARY:
                return candidate, None
            if candidate in SYNONYMS:
                return SYNONYMS[candidate]
        return None


def _modify(linear: np.ndarray, modifier: str | None) -> np.ndarray:
    """A linear RGB colour [3] made darker / lighter / more saturated (in CIELAB: L* and a*, b* scaled)."""
    if modifier is None:
        return np.asarray(linear, dtype=np.float64)
    L, a, b = rgb2lab(np.clip(linear, 0, 1)[None, None] ** (1 / 2.2))[0, 0]  # gamma 2.2: close enough for a word
    if modifier == "dark":
        L, a, b = L * 0.6, a * 0.9, b * 0.9
    elif modifier == "light":
        L, a, b = L + 0.35 * (100.0 - L), a * 0.8, b * 0.8
    else:  # bright
        a, b = a * 1.15, b * 1.15
    return np.clip(lab2rgb(np.array([[[L, a, b]]]))[0, 0], 0, 1) ** 2.2


def linear_image(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 sRGB -> [H, W, 3] float32 linear RGB in [0, 1]."""
    return srgb_to_linear(image.astype(np.float32) / 255.0)


def scene_reference(linear: np.ndarray) -> float:
    """The scene's typical luminance that black, grey and white are judged against: the median over the image."""
    return float(np.median(luminance(linear)))


def luminance(linear: np.ndarray) -> np.ndarray:
    """[..., 3] linear sRGB -> [...] relative luminance Y."""
    return linear @ np.asarray(_Y_OF_RGB, dtype=linear.dtype)


def _chroma(linear: np.ndarray) -> np.ndarray:
    """[..., 3] linear sRGB -> [..., 2] CIELAB a*, b* of the colour scaled to luminance CHROMA_Y (shading-free)."""
    y = np.maximum(luminance(linear), 1e-6)[..., None]
    to_xyz = np.asarray(_XYZ_OF_RGB.T / _WHITE[None], dtype=linear.dtype)  # [3, 3], white-normalised
    f = np.cbrt((linear * (np.asarray(CHROMA_Y, linear.dtype) / y)) @ to_xyz)  # well above CIELAB's linear toe here
    return np.stack([500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])], axis=-1)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
