"""Stage `extract-hcam`: the Hierarchical-Context Awareness Module (paper section III-A, eq. 3).

For every image of scene.h5: dense features of the whole image (so each pixel's feature sees the image's
context), upsampled to the mask resolution, averaged over every mask of every level s, m, l and
L2-normalised. Writes hcam.h5 (see langsurf.formats.hcam). `pooling="crop"` is LangSplat's recipe instead (the
paper's "w/o HCAM" ablation): each mask's bounding box is cut out with the pixels outside the mask blanked
(black), padded to a square and encoded alone; its feature is the mean over that crop.

Resumable: each finished image is written atomically to DATA/.hcam.parts/ before the next one starts; a rerun
keeps the images already done (in a previous hcam.h5 or in the parts folder) when their file digest and the
options match, and the final hcam.h5 is assembled and renamed into place only at the end.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import scipy.sparse
import torch

from langsurf import scene_folder
from langsurf.errors import Interrupted, LangsurfError
from langsurf.formats import hcam as hcam_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import check_writable, file_digest
from langsurf.formats.hcam import Hcam, HcamImage
from langsurf.models.base import LEVELS, DenseEncoder, MaskGenerator
from langsurf.models.registry import make_encoder, make_mask_generator
from langsurf.progress import Progress, no_progress

PARTS_DIR = ".hcam.parts"
POOLINGS = ("hcam", "crop")
PREVIEW_DIR = "hcam_preview"


@dataclass
class ExtractHcamConfig:
    encoder: str = "palette"  # backend spec, see langsurf.models.registry
    masks: str = "classic"  # backend spec
    max_image_size: int = 640  # longest image side in pixels for features and maps; 0 = full size
    points_per_side: int | None = None  # SAM backends: the prompt grid (None: LangSplat's 32 x 32)
    pooling: str = "hcam"  # "hcam": mask pooling of the whole image's dense features; "crop": LangSplat's crops
    preview: bool = False  # write PNGs of the masks and a PCA colouring of the features
    force: bool = False  # recompute every image even if hcam.h5 is up to date


@dataclass
class ExtractHcamResult:
    path: Path
    images: int
    computed: int  # images computed in this run
    reused: int  # images kept from an earlier (possibly interrupted) run
    up_to_date: bool  # nothing to do
    encoder: str
    masks: str
    dim: int
    width: int  # of the first image's maps
    height: int
    segments: dict[str, float]  # level -> mean segments per image
    seconds: float
    seconds_per_image: float  # over the computed images (NaN if none)
    preview_dir: Path | None
    no_segment: list[str]  # images for which the mask generator found no segment at any level


def run_extract_hcam(data: Path, config: ExtractHcamConfig, progress: Progress = no_progress) -> ExtractHcamResult:
    """Extract hcam.h5 for the scene in folder `data`."""
    start = time.perf_counter()
    scene_path = data / scene_folder.SCENE
    if config.max_image_size < 0:
        raise LangsurfError(f"--max-image-size {config.max_image_size}: must be positive, or 0 for full size")
    if config.pooling not in POOLINGS:
        raise LangsurfError(f"--pooling {config.pooling!r}: use one of {', '.join(POOLINGS)}")
    check_writable(data)
    scene = scene_folder.read_scene(scene_path)
    encoder = make_encoder(config.encoder)
    masker = make_mask_generator(config.masks, config.points_per_side)
    options = _jsonable({
        "encoder": encoder.name, "encoder_options": _options_of(encoder),
        "masks": masker.name, "masks_options": _options_of(masker),
        "max_image_size": config.max_image_size,
        **({"pooling": config.pooling} if config.pooling != "hcam" else {}),  # hcam.h5 files of before stay valid
    })
    paths = [scene.image_path(data, i) for i in range(len(scene.images))]
    by_image = scene_format.verify_image_files(scene, scene_path)
    digests = [by_image[img.name] for img in scene.images]
    out = data / scene_folder.HCAM
    parts = data / PARTS_DIR
    if config.force:
        shutil.rmtree(parts, ignore_errors=True)

    done: dict[int, HcamImage] = {}
    if out.is_file() and not config.force:
        previous = hcam_format.read(out)
        if previous.options != options:
            raise LangsurfError(
                f"{out} exists and was made with other options ({_diff(previous.options, options)}); "
                "pass --force to recompute it"
            )
        by_name = {img.name: img for img in previous.images}
        for i, (img, digest) in enumerate(zip(scene.images, digests)):
            old = by_name.get(img.name)
            if old is not None and old.digest == digest:
                done[i] = old
        if len(done) == len(scene.images) == len(previous.images):
            preview_dir = _write_missing_previews(data, previous) if config.preview else None
            return _result(out, previous, 0, len(done), True, start, [], preview_dir)
        for old in done.values():
            old.latents = None  # the image set changes: the autoencoder must be refitted
    for i, digest in enumerate(digests):
        part = parts / f"{i:05d}.h5"
        if i not in done and part.is_file():
            try:
                saved = hcam_format.read(part)
            except LangsurfError:
                continue  # a part from an incompatible run; it is recomputed
            if saved.options == options and len(saved.images) == 1 and saved.images[0].digest == digest:
                done[i] = saved.images[0]
    reused = len(done)

    preview_dir = data / PREVIEW_DIR if config.preview else None
    timings: list[float] = []
    progress("extract-hcam", len(done), len(scene.images))
    try:
        for i, path in enumerate(paths):
            if i in done:
                continue
            t0 = time.perf_counter()
            image = scene_folder.read_image(path, config.max_image_size)
            seg, features = extract_image(image, encoder, masker, config.pooling)
            done[i] = HcamImage(scene.images[i].name, digests[i], seg, features)
            timings.append(time.perf_counter() - t0)
            hcam_format.write(parts / f"{i:05d}.h5", Hcam(encoder.name, masker.name, encoder.dim, [done[i]], {"scene": ""}, options))
            if preview_dir is not None:
                write_preview(_preview_path(data, done[i].name), done[i])
            progress("extract-hcam", len(done), len(scene.images), image=scene.images[i].name)
    except KeyboardInterrupt:
        raise Interrupted(
            f"extract-hcam stopped after {len(done)} of {len(scene.images)} images; they are kept in {parts}; "
            "run the same command again to continue"
        ) from None

    hcam = Hcam(encoder.name, masker.name, encoder.dim, [done[i] for i in range(len(scene.images))],
                {"scene": file_digest(scene_path)}, options)
    if len(_no_segment(hcam)) == len(hcam.images):  # well-formed empty levels would train nothing
        raise LangsurfError(f"--masks {config.masks}: no segment in any of the {len(hcam.images)} images (broken or "
                            "untrained weights?); check the model, or use --masks classic")
    hcam_format.write(out, hcam)
    shutil.rmtree(parts, ignore_errors=True)
    if preview_dir is not None:  # images reused from an earlier run get their preview too
        _write_missing_previews(data, hcam)
    return _result(out, hcam, len(timings), reused, False, start, timings, preview_dir)


def extract_image(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    encoder: DenseEncoder,
    masker: MaskGenerator,
    pooling: str = "hcam",
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Segment maps (level -> [H, W] int32) and pooled features (level -> [M, D] float32) of one image."""
    h, w = image.shape[:2]
    masks = masker.generate(image)
    seg, feats = {}, {}
    if pooling == "crop":
        for level in LEVELS:
            crops = crop_features(image, masks[level], encoder)  # [M, D], one row per mask, pooled alone
            seg[level], feats[level] = pool_masks(crops.T[:, None, :], masks[level], per_mask=True)
        return seg, feats
    dense = upsample(encoder.encode_image(image), h, w)
    for level in LEVELS:
        seg[level], feats[level] = pool_masks(dense, masks[level])
    return seg, feats


def crop_features(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    masks: list[np.ndarray],  # M bool [H, W]
    encoder: DenseEncoder,
) -> np.ndarray:
    """[M, D] LangSplat's per-mask features: the mask's bounding box with the rest blanked (black), padded to a
    square, encoded alone and averaged over the crop (zeros for an empty mask)."""
    rows = []
    for m in masks:
        ys, xs = np.nonzero(m)
        if len(ys) == 0:
            rows.append(np.zeros(encoder.dim, np.float32))
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        crop = np.where(m[y0:y1, x0:x1, None], image[y0:y1, x0:x1], 0).astype(np.uint8)
        side = max(crop.shape[:2])
        square = np.zeros((side, side, 3), np.uint8)
        oy, ox = (side - crop.shape[0]) // 2, (side - crop.shape[1]) // 2
        square[oy : oy + crop.shape[0], ox : ox + crop.shape[1]] = crop
        f = encoder.encode_image(square)
        rows.append(f.reshape(f.shape[0], -1).mean(axis=1))
    return np.stack(rows).astype(np.float32) if rows else np.zeros((0, encoder.dim), np.float32)


def upsample(features: np.ndarray, height: int, width: int) -> np.ndarray:
    """[D, h, w] -> [D, height, width] float32, bilinear (half-pixel centres, as torch and OpenCV)."""
    if features.shape[1:] == (height, width):
        return features.astype(np.float32, copy=False)
    t = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))[None]
    return torch.nn.functional.interpolate(t, size=(height, width), mode="bilinear", align_corners=False)[0].numpy()


def pool_masks(
    features: np.ndarray,  # [D, H, W] dense features at mask resolution, or with per_mask [D, 1, M]
    masks: list[np.ndarray],  # M bool [H, W]
    per_mask: bool = False,  # features[:, 0, j] is mask j's feature already (crop pooling)
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3: each mask's average feature, L2-normalised, and the level's disjoint segment map.

    Returns seg [H, W] int32 (masks painted largest first, so the smallest wins where they overlap; -1 where
    none) and features [M', D] float32, where M' drops empty masks and masks hidden entirely by smaller ones.
    Each feature is pooled over its whole mask, including the pixels a smaller mask covers in `seg`.
    """
    d = features.shape[0]
    h, w = masks[0].shape if per_mask and masks else features.shape[1:]
    pixels = [np.flatnonzero(m) for m in masks]  # each mask's pixel indices into the flattened image
    areas = np.array([len(p) for p in pixels], dtype=np.int64)
    order = [int(i) for i in np.argsort(-areas, kind="stable") if areas[i] > 0]
    painted = np.full(h * w, -1, dtype=np.int64)
    for rank, i in enumerate(order):
        painted[pixels[i]] = rank
    visible = np.unique(painted[painted >= 0])  # ranks still visible
    remap = np.full(len(order) + 1, -1, dtype=np.int32)  # the last entry maps painted -1 to -1
    remap[visible] = np.arange(len(visible), dtype=np.int32)
    seg = remap[painted].reshape(h, w)
    kept = [order[r] for r in visible]
    if not kept:
        return seg, np.zeros((0, d), dtype=np.float32)
    if per_mask:
        pooled = np.ascontiguousarray(features[:, 0, kept].T, dtype=np.float32)
        return seg, pooled / np.maximum(np.linalg.norm(pooled, axis=1, keepdims=True), 1e-12)
    # the sum over each mask as one sparse [M', H*W] x [H*W, D] product
    indptr = np.concatenate([[0], np.cumsum(areas[kept])])
    indices = np.concatenate([pixels[i] for i in kept])
    weights = np.repeat(1.0 / areas[kept], areas[kept]).astype(np.float32)
    averaging = scipy.sparse.csr_matrix((weights, indices, indptr), shape=(len(kept), h * w))
    pooled = np.asarray(averaging @ features.reshape(d, h * w).T, dtype=np.float32)
    norms = np.linalg.norm(pooled, axis=1, keepdims=True)
    return seg, pooled / np.maximum(norms, 1e-12)


def write_preview(path: Path, img: HcamImage) -> None:
    """A PNG: top row the s/m/l segments in random colours, bottom row a PCA colouring of their features."""
    rng = np.random.default_rng(0)
    feats = np.concatenate([img.features[level] for level in LEVELS])
    centred = feats - feats.mean(axis=0)
    basis = np.linalg.svd(centred, full_matrices=False)[2][:3] if len(feats) > 1 else np.eye(3, feats.shape[1])
    proj = centred @ basis.T
    proj = np.pad(proj, ((0, 0), (0, 3 - proj.shape[1])))
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    pca_colours = (255 * (proj - lo) / np.maximum(hi - lo, 1e-9)).astype(np.uint8)
    top, bottom, offset = [], [], 0
    for level in LEVELS:
        seg, m = img.seg[level], len(img.features[level])
        random_colours = np.vstack([rng.integers(40, 256, (m, 3)), np.zeros((1, 3))]).astype(np.uint8)
        top.append(random_colours[np.where(seg >= 0, seg, m)])
        level_pca = np.vstack([pca_colours[offset : offset + m], np.zeros((1, 3), np.uint8)])
        bottom.append(level_pca[np.where(seg >= 0, seg, m)])
        offset += m
    grid = np.vstack([np.hstack(top), np.hstack(bottom)])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))


def _preview_path(data: Path, image_name: str) -> Path:
    """DATA/hcam_preview/<flat image name>.png"""
    return data / PREVIEW_DIR / (scene_folder.flat_name(image_name) + ".png")


def _write_missing_previews(data: Path, hcam: Hcam) -> Path:
    for img in hcam.images:
        if not _preview_path(data, img.name).is_file():
            write_preview(_preview_path(data, img.name), img)
    return data / PREVIEW_DIR


def _result(path: Path, hcam: Hcam, computed: int, reused: int, up_to_date: bool, start: float,
            timings: list[float], preview_dir: Path | None) -> ExtractHcamResult:
    first = hcam.images[0]
    return ExtractHcamResult(
        path=path, images=len(hcam.images), computed=computed, reused=reused, up_to_date=up_to_date,
        encoder=hcam.encoder, masks=hcam.masks, dim=hcam.dim, width=first.width, height=first.height,
        segments={level: float(np.mean([len(img.features[level]) for img in hcam.images])) for level in LEVELS},
        seconds=time.perf_counter() - start,
        seconds_per_image=float(np.median(timings)) if timings else float("nan"),
        preview_dir=preview_dir,
        no_segment=_no_segment(hcam),
    )


def _no_segment(hcam: Hcam) -> list[str]:
    return [img.name for img in hcam.images if not any(len(img.features[level]) for level in LEVELS)]


def _options_of(backend: Any) -> dict[str, Any]:
    options = getattr(backend, "options", None)
    return options() if callable(options) else {}


def _jsonable(options: dict[str, Any]) -> dict[str, Any]:
    """The options as they read back from an artifact (JSON round trip), so they compare equal."""
    return json.loads(json.dumps(options, sort_keys=True, default=str))


def _diff(old: dict[str, Any], new: dict[str, Any]) -> str:
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys)
