"""The built-in offline encoder "palette": features are soft assignments over a vocabulary of named colours.

It needs no weights, so the whole pipeline runs offline, and it is honest about what it knows: colour words.

Image side. Each pixel's CIELAB value is compared with prototypes of every named colour (the colour itself and,
for chromatic colours, shaded versions of it, so that a red object in shadow stays red rather than turning
brown); a softmax of the negative distance over prototypes, summed per name, gives a distribution p over the
K names. Text side. Colour words (and synonyms, with "dark"/"light" modifiers) are turned into CIELAB points and
assigned in exactly the same way, so image and text share one space.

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
from skimage.color import rgb2lab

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
ACHROMATIC = ("white", "black", "grey")  # shading a white object gives grey: these get no shaded prototypes
SHADES = (1.0, 0.6, 0.35)  # linear-light factors of the chromatic prototypes (direct light to shadow)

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

    def __init__(self, temperature: float = 6.0, lightness_weight: float = 0.5, blur_sigma: float = 1.0, max_size: int = 400) -> None:
        """temperature: CIELAB distance scale of the softmax (smaller = sharper);
        lightness_weight: weight of the L* difference (< 1: shading matters less than hue);
        blur_sigma: pixels of Gaussian blur before assignment (averages texture and noise);
        max_size: larger images are encoded downscaled to this longest side (features [K, h, w] are then
        coarser than the image; extract-hcam upsamples them), which keeps the time per image constant."""
        self.name = "palette"
        self.names = tuple(VOCABULARY)
        self.dim = len(self.names)
        self.temperature = temperature
        self.lightness_weight = lightness_weight
        self.blur_sigma = blur_sigma
        self.max_size = max_size
        protos, owner = [], []
        for k, (name, rgb) in enumerate(VOCABULARY.items()):
            linear = _srgb_to_linear(np.asarray(rgb, np.float64) / 255.0)
            for shade in (1.0,) if name in ACHROMATIC else SHADES:
                protos.append(_linear_to_srgb(linear * shade))
                owner.append(k)
        self._proto_lab = rgb2lab(np.asarray(protos)[None])[0]  # [P, 3]
        self._name_starts = np.searchsorted(owner, np.arange(self.dim))  # [K] first prototype of each name
        self._base_lab = {name: rgb2lab(np.asarray(rgb, np.float64)[None, None] / 255.0)[0, 0] for name, rgb in VOCABULARY.items()}

    def options(self) -> dict[str, float]:
        return {"temperature": self.temperature, "lightness_weight": self.lightness_weight, "blur_sigma": self.blur_sigma, "max_size": self.max_size}

    def assign(self, lab: np.ndarray) -> np.ndarray:
        """lab [..., 3] CIELAB -> [..., K] float32 distribution over the vocabulary's names."""
        x = np.asarray(lab, dtype=np.float32).reshape(-1, 3)
        sq = np.zeros((len(x), len(self._proto_lab)), dtype=np.float32)  # [N, P] weighted squared distances
        for ch, weight in enumerate((self.lightness_weight, 1.0, 1.0)):
            sq += (weight * (x[:, ch : ch + 1] - self._proto_lab[:, ch].astype(np.float32))) ** 2
        dist = np.sqrt(sq)
        w = np.exp((dist.min(axis=1, keepdims=True) - dist) / np.float32(self.temperature))
        p = np.add.reduceat(w, self._name_starts, axis=1)  # prototypes are stored grouped by name
        p /= p.sum(axis=1, keepdims=True)
        return p.reshape(np.shape(lab)[:-1] + (self.dim,))

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """image [H, W, 3] uint8 RGB -> features [K, h, w] float32, the per-pixel name distribution, L2-normalised
        (h, w = H, W up to max_size)."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an [H, W, 3] RGB image, got shape {image.shape}")
        image = fit_within(image, self.max_size)
        rgb = image.astype(np.float32) / 255.0
        if self.blur_sigma > 0:
            rgb = gaussian_filter(rgb, sigma=(self.blur_sigma, self.blur_sigma, 0))
        p = self.assign(rgb2lab(rgb).astype(np.float32))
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
            dists.append(self.assign(_modify(self._base_lab[name], modifier or own_modifier)))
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


def _modify(lab: np.ndarray, modifier: str | None) -> np.ndarray:
    """A CIELAB point made darker / lighter / more saturated."""
    L, a, b = lab
    if modifier == "dark":
        return np.array([L * 0.6, a * 0.9, b * 0.9])
    if modifier == "light":
        return np.array([L + 0.35 * (100.0 - L), a * 0.8, b * 0.8])
    if modifier == "bright":
        return np.array([L, a * 1.15, b * 1.15])
    return np.asarray(lab, dtype=np.float64)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(np.clip(c, 0, None), 1 / 2.4) - 0.055)
