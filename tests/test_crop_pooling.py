"""`extract-hcam --pooling crop` (LangSplat's per-mask crops, the paper's "w/o HCAM"): known answers on a drawn image."""

from __future__ import annotations

import numpy as np

from langsurf.models.palette import PaletteEncoder
from langsurf.stages.extract_hcam import crop_features, extract_image, pool_masks


def _image() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    img = np.zeros((64, 64, 3), np.uint8)
    img[:] = (30, 60, 220)  # blue
    yy, xx = np.mgrid[:64, :64]
    disc = (yy - 32) ** 2 + (xx - 32) ** 2 <= 14**2
    img[disc] = (220, 30, 30)  # a red disc
    square = np.zeros((64, 64), bool)
    square[2:18, 2:18] = True  # blue only, a square that fills its bounding box (no padding)
    return img, disc, square


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_crop_blanks_the_background_of_the_mask() -> None:
    enc = PaletteEncoder()
    img, disc, square = _image()
    disc_f, square_f = crop_features(img, [disc, square], enc)
    red, blue, black = (enc.encode_text(w) for w in ("red", "blue", "black"))
    # the disc's crop: red where the mask is, black in the blanked corners (21% of the square), no blue
    assert _cos(disc_f, red) > _cos(disc_f, blue) + 0.5
    assert _cos(disc_f, black) > 0.1 and _cos(disc_f, blue) < 0.05
    # a mask that fills its box is its pixels' colour alone
    assert _cos(square_f, blue) > 0.95 and _cos(square_f, black) < 0.05


def test_crop_pooling_keeps_the_segment_maps_of_hcam_pooling() -> None:
    enc = PaletteEncoder()
    img, disc, square = _image()

    class Masks:  # one level's masks for every level
        def generate(self, image):
            return {lv: [disc, square] for lv in ("s", "m", "l")}

    seg_h, feat_h = extract_image(img, enc, Masks())
    seg_c, feat_c = extract_image(img, enc, Masks(), "crop")
    for lv in ("s", "m", "l"):
        np.testing.assert_array_equal(seg_h[lv], seg_c[lv])
        np.testing.assert_allclose(np.linalg.norm(feat_c[lv], axis=1), 1, atol=1e-5)
    # pool_masks orders segments largest first: the disc (615 px) is segment 0 in both
    direct = crop_features(img, [disc], enc)[0]
    np.testing.assert_allclose(feat_c["l"][0], direct / np.linalg.norm(direct), atol=1e-6)
    assert _cos(feat_h["l"][0], feat_c["l"][0]) < 0.999  # the dense features of the whole image differ from a crop's
    seg, feats = pool_masks(np.zeros((enc.dim, 1, 0), np.float32), [], per_mask=True)
    assert feats.shape == (0, enc.dim)
