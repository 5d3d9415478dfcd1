"""The built-in classic mask generator and the backend registry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.models import registry
from langsurf.models.base import LEVELS
from langsurf.models.classic_masks import ClassicMaskGenerator
from langsurf.models.palette import PaletteEncoder
from langsurf.models.relevancy import iou
from tests.scenes import OBJECTS, toy_image


@pytest.fixture(scope="module")
def generated() -> list[tuple[np.ndarray, dict[str, list[np.ndarray]]]]:
    gen = ClassicMaskGenerator()
    return [(gt, gen.generate(img)) for img, gt in (toy_image(seed) for seed in (0, 1))]


def test_levels_are_disjoint_bool_masks_from_fine_to_coarse(generated) -> None:
    for gt, masks in generated:
        assert set(masks) == set(LEVELS)
        counts = [len(masks[level]) for level in LEVELS]
        assert counts[0] >= counts[1] >= counts[2] >= len(OBJECTS) + 1
        for level in LEVELS:
            stack = np.stack(masks[level])
            assert stack.dtype == bool and stack.shape[1:] == gt.shape
            assert stack.sum(axis=0).max() == 1  # a partition: every pixel in at most one mask
            assert stack.sum() >= 0.98 * gt.size  # only tiny regions are left out


def test_l_masks_are_whole_objects(generated) -> None:
    for gt, masks in generated:
        for k in range(len(OBJECTS)):
            assert max(iou(m, gt == k) for m in masks["l"]) >= 0.85


def _boxes_on_floor(seed: int, boxes: list[tuple[slice, slice, tuple[int, int, int], float]]) -> tuple[np.ndarray, np.ndarray]:
    """320x240 textured warm-grey floor with textured boxes (rows, cols, rgb, shade) painted in order, so later
    boxes are in front. Returns image [H, W, 3] uint8 and the visible instance map [H, W] int (-1 = floor)."""
    h, w = 240, 320
    rng = np.random.default_rng(seed)
    blotch = cv2.resize(rng.normal(0, 1, (h // 16, w // 16)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.array([170.0, 160.0, 148.0]) * (1 + 0.08 * blotch)[..., None] + rng.normal(0, 6, (h, w, 3))
    gt = np.full((h, w), -1)
    for k, (rows, cols, rgb, shade) in enumerate(boxes):
        texture = 1 + 0.06 * blotch[rows, cols, None] + rng.normal(0, 0.03, (*blotch[rows, cols].shape, 1))
        img[rows, cols] = 255 * ((np.asarray(rgb) / 255.0) ** 2.2 * shade) ** (1 / 2.2) * texture
        gt[rows, cols] = k
    return np.clip(img, 0, 255).astype(np.uint8), gt


def test_l_splits_touching_objects_of_one_colour() -> None:
    # An orange box behind another, to its upper right; they differ only by the shading of their faces, which
    # merging by colour ignores (the old generator gave one l mask: IoU 0.55 and 0.45).
    orange = (235, 130, 30)
    img, gt = _boxes_on_floor(0, [(slice(60, 135), slice(140, 220), orange, 0.75), (slice(100, 200), slice(80, 150), orange, 1.0)])
    masks = ClassicMaskGenerator().generate(img)["l"]
    for k in range(2):
        assert max(iou(m, gt == k) for m in masks) >= 0.85


def test_l_splits_an_object_behind_another_of_its_width() -> None:
    # An orange box standing above and behind another of about its width: their union has no narrow place for
    # the distance-transform watershed to cut at, only two concavities where the outlines meet (the generator
    # without the cut between concavities gave one l mask: IoU 0.37 and 0.63).
    orange = (235, 130, 30)
    img, gt = _boxes_on_floor(0, [(slice(40, 115), slice(125, 200), orange, 0.85), (slice(100, 200), slice(110, 190), orange, 1.0)])
    masks = ClassicMaskGenerator().generate(img)["l"]
    for k in range(2):
        assert max(iou(m, gt == k) for m in masks) >= 0.85


def test_l_keeps_an_object_whole_when_another_hides_its_middle() -> None:
    # The visible part of the back box is two blobs joined along its top edge, but the box in front fills the
    # gap between them, so it is one occluded object (without that test it is cut in two: IoU 0.49).
    img, gt = _boxes_on_floor(0, [(slice(80, 160), slice(60, 260), (235, 130, 30), 1.0), (slice(92, 200), slice(125, 195), (40, 75, 215), 1.0)])
    masks = ClassicMaskGenerator().generate(img)["l"]
    for k in range(2):
        assert max(iou(m, gt == k) for m in masks) >= 0.85


def test_a_checkered_object_is_one_l_mask() -> None:
    """A box painted in 12-pixel checkers of orange and a shade 25 L* darker, its left face in full light and its
    right face at 0.4, on the textured floor: one l mask covers it (mean colours of the squares and faces are
    far apart; their names agree). Without the name merge l splits it."""
    from skimage.color import lab2rgb, rgb2lab

    orange = np.array([245, 135, 25])
    lab = rgb2lab(orange[None, None] / 255.0)[0, 0]
    dark = np.round(255 * lab2rgb(np.array([[[lab[0] - 25, lab[1], lab[2]]]]))[0, 0]).astype(int)
    img, gt = _boxes_on_floor(3, [(slice(60, 180), slice(90, 230), (0, 0, 0), 1.0)])
    ys, xs = np.mgrid[60:180, 90:230]
    squares = np.where((((ys // 12) + (xs // 12)) % 2 == 0)[..., None], orange, dark) / 255.0
    shade = np.where(xs < 160, 1.0, 0.4)[..., None]
    img[60:180, 90:230] = np.round(255 * ((squares**2.2) * shade) ** (1 / 2.2))
    obj = gt == 0
    best = max(iou(m, obj) for m in ClassicMaskGenerator().generate(img)["l"])
    assert best >= 0.9
    assert max(iou(m, obj) for m in ClassicMaskGenerator(merge_names=False).generate(img)["l"]) < best


def test_a_black_object_on_a_dark_floor_is_its_own_l_mask() -> None:
    img, gt = _boxes_on_floor(4, [(slice(80, 160), slice(120, 200), (28, 28, 30), 1.0)])
    img = (img.astype(np.float64) * 0.45).astype(np.uint8)  # a dark grey floor; the box darker still
    assert max(iou(m, gt == 0) for m in ClassicMaskGenerator().generate(img)["l"]) >= 0.9
    assert max(iou(m, gt == 0) for m in ClassicMaskGenerator(merge_names=False).generate(img)["l"]) < 0.9


def test_small_dark_spots_of_a_dark_floor_stay_with_the_floor(monkeypatch: pytest.MonkeyPatch) -> None:
    """Spots as dark as black paint but smaller than NAME_MIN_AREA of the image join the floor's l mask; a black
    box of object size stays apart."""
    from langsurf.models import classic_masks

    img, gt = _boxes_on_floor(5, [(slice(80, 160), slice(120, 200), (28, 28, 30), 1.0)])
    img = (img.astype(np.float64) * 0.45).astype(np.uint8)
    spots = np.zeros(gt.shape, bool)
    for y, x in [(20, 30), (30, 250), (190, 40), (200, 260), (120, 60), (110, 270)]:
        spots[y : y + 12, x : x + 12] = True
    img[spots] = 12
    floor = (gt < 0) & ~spots

    def floor_mask_takes_the_spots() -> bool:
        masks = ClassicMaskGenerator().generate(img)["l"]
        room = max(masks, key=lambda m: (m & floor).sum())
        assert max(iou(m, gt == 0) for m in masks) >= 0.9
        return (room & spots).sum() >= 0.9 * spots.sum()

    assert floor_mask_takes_the_spots()
    monkeypatch.setattr(classic_masks, "NAME_MIN_AREA", 0.0)
    assert not floor_mask_takes_the_spots()


def test_min_area_drops_small_regions() -> None:
    img, _ = toy_image(0)
    gen = ClassicMaskGenerator(min_area=0.01)
    for level, masks in gen.generate(img).items():
        assert min(m.sum() for m in masks) >= 0.01 * img.shape[0] * img.shape[1]


def test_registry_builds_the_builtin_backends() -> None:
    assert isinstance(registry.make_encoder("palette"), PaletteEncoder)
    assert isinstance(registry.make_mask_generator("classic"), ClassicMaskGenerator)
    kinds = {(kind, spec) for kind, spec, _ in registry.BACKENDS}
    assert {("encoder", "palette"), ("encoder", "onnx:DIR"), ("masks", "classic"), ("masks", "transformers:DIR_OR_ID")} <= kinds


@pytest.mark.parametrize("spec", ["clip", "palette:x", "onnx:", "onnx", "transformers:", "classic"])
def test_registry_rejects_unknown_encoders(spec: str) -> None:
    with pytest.raises(LangsurfError, match="unknown backend.*palette"):
        registry.make_encoder(spec)


def test_registry_rejects_unknown_mask_generators() -> None:
    with pytest.raises(LangsurfError, match="--masks 'sam'.*classic"):
        registry.make_mask_generator("sam")


def test_registry_reports_a_missing_backend_module(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "langsurf.models.hf", None)  # makes `import langsurf.models.hf` fail
    with pytest.raises(LangsurfError, match="transformers backend is not available.*langsurf\\[transformers\\]"):
        registry.make_encoder("transformers:openai/clip-vit-base-patch16")
    monkeypatch.setitem(sys.modules, "langsurf.models.onnx_sam", None)
    with pytest.raises(LangsurfError, match="onnx backend is not available"):
        registry.make_mask_generator("onnx:/nonexistent")


def test_large_images_are_segmented_downscaled_at_full_size() -> None:
    img, gt = toy_image(0, h=480, w=640)
    masks = ClassicMaskGenerator(max_size=320).generate(img)
    for level in LEVELS:
        assert all(m.shape == (480, 640) for m in masks[level])
    for k in range(len(OBJECTS)):
        assert max(iou(m, gt == k) for m in masks["l"]) >= 0.85


def _black_box_and_its_shadow(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """320x240: a dark grey floor (the hard preset's, log-normal texture of +-0.5 stops) with a black box (the
    synthetic scenes' black, 28 28 30) striped in a lighter shade (54 55 57, a third of its area) and carrying a
    white highlight, its right face turned from the light (0.3), and its cast shadow (0.3) on the floor beside it.
    Returns image [H, W, 3] uint8, the box [H, W] bool and the shadow [H, W] bool."""
    h, w = 240, 320
    rng = np.random.default_rng(seed)
    blotch = cv2.resize(rng.normal(0, 1, (h // 8, w // 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    ys, xs = np.mgrid[0:h, 0:w]
    box = (ys >= 70) & (ys < 170) & (xs >= 90) & (xs < 190)
    shadow = (ys >= 130) & (ys < 200) & (xs >= 190) & (xs < 290)

    def linear(rgb: tuple[int, int, int]) -> np.ndarray:
        return (np.asarray(rgb, np.float64) / 255.0) ** 2.2

    floor = linear((74, 70, 66)) * (2.0 ** (0.5 * blotch))[..., None]
    paint = np.where((ys % 12 < 4)[..., None], linear((54, 55, 57)), linear((28, 28, 30)))
    light = np.where(shadow | (box & (xs >= 150)), 0.3, 1.0)[..., None]
    img = np.where(box[..., None], paint, floor) * light
    img[box & (ys >= 80) & (ys < 88) & (xs >= 100) & (xs < 116)] = 0.8
    img = 255 * np.clip(img, 0, 1) ** (1 / 2.2) + rng.normal(0, 1.5, (h, w, 3))
    return np.clip(np.round(img), 0, 255).astype(np.uint8), box, shadow


@pytest.mark.parametrize("seed", [0, 1])
def test_a_shaded_patterned_black_object_is_one_black_l_mask(seed: int) -> None:
    """The box's lighter stripes, highlight and lit face pull its mean colour up to grey (the former rule then
    merged it into the floor: best l IoU 0.13); named by its median luminance it stays one l mask, whose pooled
    palette feature is black, while its cast shadow, dark but not darker than shadow explains, joins the floor."""
    img, box, shadow = _black_box_and_its_shadow(seed)
    palette = PaletteEncoder()
    dense = palette.encode_image(img)  # [K, H, W]

    masks = ClassicMaskGenerator().generate(img)["l"]
    obj = max(masks, key=lambda m: iou(m, box))
    room = max(masks, key=lambda m: (m & ~box & ~shadow).sum())
    assert iou(obj, box) >= 0.9
    assert palette.names[int(dense[:, obj].mean(axis=1).argmax())] == "black"
    assert (room & shadow).sum() >= 0.9 * shadow.sum()
