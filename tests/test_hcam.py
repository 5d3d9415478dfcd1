"""hcam.h5 and `extract-hcam`: pooling (eq. 3) on hand-computed cases, the format, resumability, bad input,
and relevancy on hand-drawn images whose answer is known."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from langsurf.cli.main import app
from langsurf.errors import Interrupted, LangsurfError
from langsurf.formats import hcam as hcam_format
from langsurf.formats.common import file_digest
from langsurf.formats.hcam import Hcam
from langsurf.models import relevancy as rel
from langsurf.models.palette import PaletteEncoder
from langsurf.stages import extract_hcam as stage
from langsurf.stages.extract_hcam import ExtractHcamConfig, pool_masks, run_extract_hcam
from tests.scenes import OBJECTS, toy_image, toy_scene
from tests.helpers import hcam_image

def segment_miou(hcam: Hcam, gts: list[np.ndarray], encoder: PaletteEncoder) -> float:
    """LangSplat's 2D mIoU of every object category over the images: relevancy of the pooled features painted
    into each level's segment map, best level per prompt, smoothed, min-max normalised, thresholded."""
    negatives = rel.negative_embeddings(encoder)
    ious = []
    for img, gt in zip(hcam.images, gts):
        for k, (name, _) in enumerate(OBJECTS):
            q = encoder.encode_text(name)
            maps = {lv: rel.segment_relevancy(img.seg[lv], rel.relevancy(img.features[lv], q, negatives)) for lv in img.seg}
            pred, _ = rel.predict_mask(maps, smooth_size=5)
            ious.append(rel.iou(pred, gt == k))
    return float(np.mean(ious))


# --- eq. 3 pooling, hand-computed ---------------------------------------------------------------------------


def test_pool_masks_hand_computed() -> None:
    feats = np.zeros((2, 2, 3), np.float32)  # D=2, H=2, W=3
    feats[0] = [[1, 1, 0], [0, 0, 0]]
    feats[1] = [[0, 1, 1], [1, 1, 1]]
    big = np.ones((2, 3), bool)
    small = np.zeros((2, 3), bool)
    small[0, 0] = True
    hidden = small.copy()  # same size as `small`, painted first, so `small` covers it entirely
    empty = np.zeros((2, 3), bool)
    seg, pooled = pool_masks(feats, [hidden, big, empty, small])
    # painted largest first: big -> 0, hidden -> 1, small -> 2; hidden is then invisible and dropped
    assert seg.dtype == np.int32
    np.testing.assert_array_equal(seg, [[1, 0, 0], [0, 0, 0]])
    assert pooled.shape == (2, 2)
    mean_big = np.array([2 / 6, 5 / 6])  # pooled over the whole mask, including the pixel `small` takes
    np.testing.assert_allclose(pooled[0], mean_big / np.linalg.norm(mean_big), rtol=1e-6)
    np.testing.assert_allclose(pooled[1], [1.0, 0.0], atol=1e-7)


def test_pool_masks_no_masks() -> None:
    seg, pooled = pool_masks(np.ones((4, 3, 3), np.float32), [])
    assert (seg == -1).all() and pooled.shape == (0, 4)


def test_upsample_keeps_constant_maps_and_shapes() -> None:
    f = np.ones((5, 4, 6), np.float32) * np.arange(5, dtype=np.float32)[:, None, None]
    up = stage.upsample(f, 8, 12)
    assert up.shape == (5, 8, 12)
    np.testing.assert_allclose(up, np.broadcast_to(f[:, :1, :1], (5, 8, 12)))


# --- relevancy and 2D metrics on arrays whose answer is known -------------------------------------------------


def test_relevancy_matches_softmax_formula() -> None:
    rng = np.random.default_rng(0)
    f, q, negs = rng.normal(size=(7, 4)), rng.normal(size=4), rng.normal(size=(3, 4))
    got = rel.relevancy(f, q, negs)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    for i in range(7):
        shares = []
        for n in negs:
            logits = 10 * np.array([unit(f[i]) @ unit(q), unit(f[i]) @ unit(n)])
            shares.append(np.exp(logits[0]) / np.exp(logits).sum())
        assert got[i] == pytest.approx(min(shares))


def test_predict_mask_picks_level_and_thresholds() -> None:
    gt = np.zeros((20, 20), bool)
    gt[5:15, 5:15] = True
    good = np.where(gt, 0.9, 0.1)
    weak = np.full((20, 20), 0.3)
    mask, level = rel.predict_mask({"s": weak, "m": good}, smooth_size=1)
    assert level == "m" and rel.iou(mask, gt) == 1.0
    assert rel.iou(np.zeros_like(gt), gt) == 0.0 and rel.iou(np.zeros_like(gt), np.zeros_like(gt)) == 1.0
    assert rel.normalise(np.array([2.0, 4.0, 3.0])).tolist() == [0.0, 1.0, 0.5]


def test_level_rules_coarsest_and_langsplat_max() -> None:
    """A whole object at l (relevancy 0.97) against one pure stripe of it at s (0.999): LangSplat's rule takes the
    stripe, "coarsest" the object; on CLIP-like maps (0.5 background, 0.66 against 0.60) both keep the best."""
    obj = np.zeros((30, 30), bool)
    obj[5:25, 5:25] = True
    stripe = np.zeros_like(obj)
    stripe[5:9, 5:25] = True
    palette_like = {"s": np.where(stripe, 0.999, 0.1), "m": np.where(stripe, 0.99, 0.1), "l": np.where(obj, 0.97, 0.1)}
    assert rel.predict_mask(palette_like, smooth_size=1, rule="max")[1] == "s"
    mask, level = rel.predict_mask(palette_like, smooth_size=1)
    assert level == "l" and rel.iou(mask, obj) == 1.0
    clip_like = {"s": np.where(stripe, 0.66, 0.5), "l": np.where(obj, 0.60, 0.5)}
    assert rel.predict_mask(clip_like, smooth_size=1)[1] == "s" == rel.predict_mask(clip_like, smooth_size=1, rule="max")[1]
    with pytest.raises(ValueError, match="unknown level rule"):
        rel.choose_level(palette_like, rule="best")


def test_localisation_hit() -> None:
    m = np.zeros((40, 40))
    m[30:36, 2:8] = 1.0
    assert rel.localisation_hit(m, np.array([[0, 28, 10, 38]]), size=5)
    assert not rel.localisation_hit(m, np.array([[20, 0, 40, 20]]), size=5)
    np.testing.assert_array_equal(rel.mask_box(m > 0), [2, 30, 8, 36])


def test_segment_relevancy_paints_segments() -> None:
    seg = np.array([[0, 1], [-1, 1]], np.int32)
    np.testing.assert_allclose(rel.segment_relevancy(seg, np.array([0.2, 0.7])), [[0.2, 0.7], [0.0, 0.7]])


# --- format -----------------------------------------------------------------------------------------------------


def test_format_round_trip(tmp_path: Path) -> None:
    h = Hcam("palette", "classic", 4, [hcam_image("a.png"), hcam_image("b.png")], {"scene": "x"}, {"encoder": "palette"})
    hcam_format.write(tmp_path / "hcam.h5", h)
    r = hcam_format.read(tmp_path / "hcam.h5")
    assert [i.name for i in r.images] == ["a.png", "b.png"] and r.dim == 4 and r.options == {"encoder": "palette"}
    np.testing.assert_array_equal(r.images[1].seg["m"], h.images[1].seg["m"])
    np.testing.assert_allclose(r.images[1].features["l"], h.images[1].features["l"])
    assert r.images[0].latents is None and not r.has_latents
    assert r.images[0].width == 3 and r.images[0].height == 1
    assert hcam_format.read(tmp_path / "hcam.h5", maps=False).images[0].seg == {}


def test_format_rejects_inconsistent_data(tmp_path: Path) -> None:
    bad = hcam_image()
    bad.seg = {lv: np.array([[0, 5, -1]], np.int32) for lv in "sml"}
    with pytest.raises(LangsurfError, match="indexes past"):
        hcam_format.write(tmp_path / "hcam.h5", Hcam("palette", "classic", 4, [bad]))
    assert not (tmp_path / "hcam.h5").exists()
    unnormalised = hcam_image()
    unnormalised.features = {lv: 2 * np.eye(2, 4, dtype=np.float32) for lv in "sml"}
    with pytest.raises(LangsurfError, match="L2-normalised"):
        hcam_format.write(tmp_path / "hcam.h5", Hcam("palette", "classic", 4, [unnormalised]))


def test_format_rejects_tampered_file(tmp_path: Path) -> None:
    hcam_format.write(tmp_path / "hcam.h5", Hcam("palette", "classic", 4, [hcam_image()]))
    with h5py.File(tmp_path / "hcam.h5", "r+") as f:
        del f["images/00000/feat_m"]
    with pytest.raises(LangsurfError, match="corrupt"):
        hcam_format.read(tmp_path / "hcam.h5")


def test_check_images_names_the_mismatch() -> None:
    h = Hcam("palette", "classic", 4, [hcam_image("a.png")])
    hcam_format.check_images(h, {"a.png": "d" * 64})
    with pytest.raises(LangsurfError, match="other images.*changed a.png"):
        hcam_format.check_images(h, {"a.png": "e" * 64})
    with pytest.raises(LangsurfError, match="missing b.png"):
        hcam_format.check_images(h, {"a.png": "d" * 64, "b.png": "d" * 64})


# --- the stage --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def extracted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[np.ndarray]]:
    root = tmp_path_factory.mktemp("toy")
    gts = toy_scene(root)
    run_extract_hcam(root, ExtractHcamConfig(preview=True))
    return root, gts


def test_extract_writes_valid_hcam_and_previews(extracted: tuple[Path, list[np.ndarray]]) -> None:
    root, gts = extracted
    h = hcam_format.read(root / "hcam.h5")
    assert h.encoder == "palette" and h.masks == "classic" and h.dim == PaletteEncoder().dim
    assert [i.name for i in h.images] == [f"view_{i:02d}.png" for i in range(3)]
    assert h.inputs["scene"] == file_digest(root / "scene.h5")
    for img in h.images:
        assert (img.height, img.width) == (240, 320)
        assert len(img.features["s"]) >= len(img.features["m"]) >= len(img.features["l"]) >= len(OBJECTS)
    assert not (root / stage.PARTS_DIR).exists()
    preview = cv2.imread(str(root / "hcam_preview" / "view_00.png"))
    assert preview.shape == (480, 960, 3)


def test_relevancy_of_pooled_features_segments_objects(extracted: tuple[Path, list[np.ndarray]]) -> None:
    root, gts = extracted
    assert segment_miou(hcam_format.read(root / "hcam.h5"), gts, PaletteEncoder()) >= 0.8


def test_l_masks_cover_whole_objects(extracted: tuple[Path, list[np.ndarray]]) -> None:
    root, gts = extracted
    for img, gt in zip(hcam_format.read(root / "hcam.h5").images, gts):
        seg = img.seg["l"]
        for k in range(len(OBJECTS)):
            best = max(rel.iou(seg == j, gt == k) for j in np.unique(seg[gt == k]) if j >= 0)
            assert best >= 0.8, (img.name, OBJECTS[k][0], best)


def test_rerun_is_up_to_date_and_other_options_are_refused(extracted: tuple[Path, list[np.ndarray]]) -> None:
    root, _ = extracted
    r = run_extract_hcam(root, ExtractHcamConfig())
    assert r.up_to_date and r.computed == 0 and r.reused == 3
    with pytest.raises(LangsurfError, match="other options.*--force"):
        run_extract_hcam(root, ExtractHcamConfig(max_image_size=160))


def test_interrupted_run_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    toy_scene(tmp_path)
    real = stage.extract_image
    calls = []

    def crash_on_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(stage, "extract_image", crash_on_third)
    with pytest.raises(Interrupted, match=f"stopped after 2 of 3 images; they are kept in {tmp_path / stage.PARTS_DIR}.*run the same command again"):
        run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=160))
    assert not (tmp_path / "hcam.h5").exists()
    assert len(list((tmp_path / stage.PARTS_DIR).glob("*.h5"))) == 2
    monkeypatch.setattr(stage, "extract_image", real)
    r = run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=160))
    assert (r.reused, r.computed, r.images) == (2, 1, 3)
    h = hcam_format.read(tmp_path / "hcam.h5")
    assert (h.images[0].width, h.images[0].height) == (160, 120)
    fresh = run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=160, force=True))
    assert fresh.computed == 3
    for a, b in zip(h.images, hcam_format.read(tmp_path / "hcam.h5").images):
        np.testing.assert_array_equal(a.seg["s"], b.seg["s"])
        np.testing.assert_allclose(a.features["l"], b.features["l"])


def test_changed_image_is_recomputed(tmp_path: Path) -> None:
    toy_scene(tmp_path)
    run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=160))
    img, _ = toy_image(7)
    cv2.imwrite(str(tmp_path / "images" / "view_01.png"), img)
    r = run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=160))
    assert (r.reused, r.computed) == (2, 1)


# --- CLI bad input: one line, exit 2 ------------------------------------------------------------------------------


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "langsurf.cli.main", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_missing_scene(tmp_path: Path) -> None:
    r = _cli("extract-hcam", str(tmp_path))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "scene.h5: not found" in r.stderr and "colmap" in r.stderr


def test_cli_unknown_backend(tmp_path: Path) -> None:
    toy_scene(tmp_path, views=1)
    result = CliRunner().invoke(app, ["extract-hcam", str(tmp_path), "--encoder", "clip"])
    assert isinstance(result.exception, LangsurfError)
    assert "unknown backend" in str(result.exception) and "palette" in str(result.exception)
    assert not (tmp_path / "hcam.h5").exists()


def test_cli_hcam_from_other_images(tmp_path: Path) -> None:
    toy_scene(tmp_path, views=2)
    run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=80))
    img, _ = toy_image(9)
    cv2.imwrite(str(tmp_path / "images" / "view_00.png"), img)
    r = _cli("fit-autoencoder", str(tmp_path), "-q")
    assert r.returncode == 2 and "other images" in r.stderr and "view_00.png" in r.stderr
    assert r.stderr.strip().count("\n") == 0
    assert not (tmp_path / "autoencoder.h5").exists()


def test_cli_summary_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    toy_scene(tmp_path, views=1)
    monkeypatch.chdir(tmp_path)  # DATA defaults to "."
    result = CliRunner().invoke(app, ["extract-hcam", "--max-image-size", "80", "--json", "-q"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["images"] == 1 and summary["map_size"] == "80x60" and summary["feature_dim"] == PaletteEncoder().dim


def test_preview_on_an_up_to_date_hcam(tmp_path: Path) -> None:
    toy_scene(tmp_path, views=2)
    run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=80))
    r = run_extract_hcam(tmp_path, ExtractHcamConfig(max_image_size=80, preview=True))
    assert r.up_to_date and r.preview_dir == tmp_path / "hcam_preview"
    assert sorted(p.name for p in r.preview_dir.iterdir()) == ["view_00.png", "view_01.png"]
