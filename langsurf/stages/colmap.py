"""The `colmap` stage: camera poses and sparse points for a scene folder, written to DATA/scene.h5.

Sources (chosen by `ColmapConfig.source`, or detected in this order):
- the previous run's source when DATA/scene.h5 came from SfM (so a rerun does not re-import its own model),
- "colmap": a COLMAP model in DATA/sparse/0 (or DATA/sparse),
- "transforms": DATA/transforms.json (nerfstudio / instant-ngp) or DATA/transforms_train.json (Blender),
- "strecha": Strecha .camera files (DATA/gt_dense_cameras, DATA/cameras, DATA/images or DATA),
- "photos": structure from motion with pycolmap on the CPU from DATA/images: SIFT features, matching,
  incremental (or global) mapping, the largest model kept, written as COLMAP binary to DATA/sparse/0.

Every result is undistorted to pinhole cameras: the images then live in DATA/undistorted/images (scene.h5's
image_dir points there) unless the source is pinhole already. DATA/undistorted/{images,sparse/0} is then a
pinhole COLMAP model beside its images, as graphdeco's convert.py leaves a folder, for every source but a
pinhole COLMAP model (whose DATA already is one): images already pinhole are hard-linked into it. It is what
graphdeco's `train.py -s`, gsplat's and nerfstudio's COLMAP parsers read; scene.h5 records the digest of each image it
points to, so later stages notice a photo replaced since. Imported scenes without sparse points get them
by triangulating SIFT matches with the known poses. The work happens in a temporary folder inside DATA whose
results are moved in at the end, so a failure leaves DATA as it was. An existing DATA/scene.h5 that is not a
valid scene.h5 (damaged, another artifact, an unknown version) is refused unless `force`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import h5py
import pycolmap

from langsurf import scene_folder
from langsurf.errors import Interrupted, LangsurfError
from langsurf.formats import scene as scene_format
from langsurf.formats.common import file_digest, check_writable, read_json_attr, remove_stale_temps, replace_folder, temp_prefix
from langsurf.formats.scene import Scene
from langsurf.importers import ImportedScene, colmap_model, digest_files, is_image, strecha, transforms_json
from langsurf.progress import Progress, no_progress

SOURCES = ("auto", "photos", "colmap", "transforms", "strecha")
MATCHERS = ("auto", "exhaustive", "sequential", "spatial")
MAPPERS = ("incremental", "global")
SFM_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
IMPORTERS: dict[str, ModuleType] = {"colmap": colmap_model, "transforms": transforms_json, "strecha": strecha}
EXHAUSTIVE_MAX_IMAGES = 150  # "auto" matching: all pairs up to this many images, sequential beyond
FOCAL_RATIO_RANGE = (0.1, 10.0)  # plausible focal length / max(width, height); outside it the model is rejected
SPARSE_DIR = "sparse/0"
UNDISTORTED_DIR = "undistorted"
EXPORTED_SOURCES = ("transforms", "strecha")  # imports that get undistorted/{images,sparse/0} written for other tools


@dataclass
class ColmapConfig:
    source: str = "auto"  # one of SOURCES
    matcher: str = "auto"  # one of MATCHERS; auto: exhaustive up to EXHAUSTIVE_MAX_IMAGES, else sequential
    mapper: str = "incremental"  # one of MAPPERS
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP camera model SfM estimates (one of SFM_CAMERA_MODELS)
    single_camera: bool | None = None  # one camera for all photos; None: one when all photos share a size
    max_image_size: int = 1024  # SIFT runs on photos downscaled to this longest side (px); COLMAP: 3200
    threads: int = -1  # -1: all cores
    force: bool = False  # redo even if scene.h5 is up to date, and replace a scene.h5 that is not valid

    def recorded(self, source: str) -> dict[str, object]:
        """The options that decide the result (recorded in scene.h5, compared for up-to-date checks)."""
        options = dataclasses.asdict(self)
        del options["threads"], options["force"]
        return {**options, "source": source}


@dataclass
class ColmapResult:
    scene_path: Path
    source: str  # photos, colmap, transforms or strecha
    images: int  # images (or posed frames) found
    registered: int  # images with a pose in scene.h5
    points: int
    mean_reprojection_error: float  # px; NaN if unknown
    seconds: float
    skipped: int = 0  # posed frames whose image is missing
    up_to_date: bool = False  # nothing was redone
    notes: list[str] = dataclasses.field(default_factory=list)  # what the import did not use or changed


def run_colmap(data_dir: Path, config: ColmapConfig, progress: Progress = no_progress) -> ColmapResult:
    """Make DATA/scene.h5 from photos (SfM) or existing poses; see the module docstring."""
    start = time.perf_counter()
    data_dir = Path(data_dir)
    _check_config(config)
    if not data_dir.is_dir():
        raise LangsurfError(f"{data_dir}: not a folder")
    check_writable(data_dir)
    scene_path = data_dir / scene_folder.SCENE
    if scene_path.is_dir():
        raise LangsurfError(f"{scene_path}: is a folder, not a scene.h5 file; move it away (--force does not delete folders)")
    existing = None if config.force else _existing_scene(scene_path)
    previous = _previous_source(scene_path)
    source = _detect(data_dir, previous) if config.source == "auto" else config.source
    if source == "photos":
        pose_files, image_files = [], _photos(data_dir)
    else:
        files = IMPORTERS[source].input_files(data_dir)
        if not files:
            raise LangsurfError(f"{data_dir}: no {source} input found (see `langsurf colmap --help` for the layouts)")
        image_files = [p for p in files if is_image(p)]
        pose_files = [p for p in files if not is_image(p)]
    # Each file is hashed once: the up-to-date check and scene.h5 need the photos' digests again when the scene
    # points at them (pinhole sources).
    digest = functools.lru_cache(maxsize=None)(lambda path: file_digest(path))
    inputs = {"poses": digest_files(pose_files, data_dir, digest), "images": digest_files(image_files, data_dir, digest)}
    options = config.recorded(source)
    if existing is not None and (done := _up_to_date(existing, scene_path, inputs, options, digest)) is not None:
        return ColmapResult(
            scene_path, source, len(image_files), len(done.images), len(done.points_xyz), done.mean_reprojection_error,
            time.perf_counter() - start, up_to_date=True,
        )
    if source == "photos" and previous != "photos" and colmap_model.find_model(data_dir) and not config.force:
        raise LangsurfError(
            f"{data_dir}: {SPARSE_DIR} already holds a COLMAP model that SfM would replace; "
            "import it with --from colmap, or pass --force to replace it"
        )
    try:
        sizes = _read_sizes(image_files, progress)
        with _pycolmap_quiet(), _workspace(data_dir) as work:
            if source == "photos":
                imported = _sfm(data_dir, image_files, sizes, config, work, progress)
            else:
                imported = IMPORTERS[source].load(data_dir, work)
                _check_imported(imported, sizes)
                if len(imported.points_xyz) == 0:
                    imported = _triangulate(imported, config, work, progress)
                if source in EXPORTED_SOURCES:
                    colmap_model.export(imported, work / UNDISTORTED_DIR)
            progress("write scene", 0, 1)
            scene = _scene(imported, data_dir, work, digest)
            scene.validate(str(scene_path))
            _install(work / UNDISTORTED_DIR, data_dir / UNDISTORTED_DIR)
            if source == "photos":
                _install(work / "sparse", data_dir / SPARSE_DIR)
            scene_format.write(scene_path, scene, inputs=inputs, options=options)
            progress("write scene", 1, 1)
    except KeyboardInterrupt:
        kept = "the earlier one is unchanged" if scene_path.exists() else "there is none yet"
        raise Interrupted(f"colmap stopped before the end: {scene_path} was not written ({kept}); run the same command again") from None
    return ColmapResult(
        scene_path, source, imported.found, len(scene.images), len(scene.points_xyz), scene.mean_reprojection_error,
        time.perf_counter() - start, skipped=imported.skipped, notes=imported.notes,
    )


def _check_config(config: ColmapConfig) -> None:
    for name, value, allowed in (
        ("--from", config.source, SOURCES),
        ("--matcher", config.matcher, MATCHERS),
        ("--mapper", config.mapper, MAPPERS),
        ("--camera-model", config.camera_model, SFM_CAMERA_MODELS),
    ):
        if value not in allowed:
            raise LangsurfError(f"{name} {value!r} is not one of {', '.join(allowed)}")
    if config.max_image_size < 64:
        raise LangsurfError(f"--max-image-size {config.max_image_size} is too small (at least 64 px)")


def _existing_scene(scene_path: Path) -> Scene | None:
    """The scene.h5 already in DATA, or None; one that is there but not valid is refused rather than replaced."""
    if not scene_path.exists():
        return None
    try:
        return scene_format.read(scene_path)
    except LangsurfError as e:
        reason = str(e).removeprefix(f"{scene_path}: ").split("; ")[0]
        raise LangsurfError(f"{scene_path}: existing file is not a valid scene.h5 ({reason}); pass --force to replace it") from e


def _previous_source(scene_path: Path) -> str | None:
    """The source recorded in an existing scene.h5, or None (missing or unreadable: it will be rewritten)."""
    try:
        with h5py.File(scene_path, "r") as f:
            return str(read_json_attr(f, "options").get("source"))
    except (OSError, ValueError, KeyError):
        return None


def _detect(data_dir: Path, previous: str | None) -> str:
    if previous == "photos" and _photos(data_dir, required=False):
        return "photos"
    if colmap_model.find_model(data_dir) is not None:
        return "colmap"
    if transforms_json.json_path(data_dir) is not None:
        return "transforms"
    if strecha.camera_files(data_dir):
        return "strecha"
    return "photos"


def _photos(data_dir: Path, required: bool = True) -> list[Path]:
    """The image files under DATA/images (recursively, sorted)."""
    folder = data_dir / "images"
    found = sorted(p for p in folder.rglob("*") if is_image(p)) if folder.is_dir() else []
    if required and not found:
        raise LangsurfError(f"{folder}: no images (.jpg, .png, .tif, .bmp) found; put the photos in DATA/images")
    if required and len(found) < 2:
        raise LangsurfError(f"{folder}: only {len(found)} image; structure from motion needs at least two")
    return found


def _up_to_date(
    scene: Scene, scene_path: Path, inputs: dict[str, str], options: dict[str, object], digest: Callable[[Path], str]
) -> Scene | None:
    """The existing scene if it was made from the same inputs with the same options and its images are unchanged.

    The images it points to can be copies (undistorted/images), so they are checked against their own digests;
    a scene that recorded none (an older scene.h5) cannot be checked, so it is remade.
    """
    same = scene.provenance["inputs"] == inputs and scene.provenance["options"] == options
    if not same or not (scene_path.parent / scene.image_dir).is_dir():
        return None
    undistorted = scene_path.parent / UNDISTORTED_DIR
    if options["source"] in EXPORTED_SOURCES or scene.image_dir == f"{UNDISTORTED_DIR}/images":
        if colmap_model.find_model(undistorted) != undistorted / colmap_model.EXPORT_MODEL_DIR:
            return None  # undistorted/sparse/0 removed, or the scene predates it
    for i, im in enumerate(scene.images):
        path = scene.image_path(scene_path.parent, i)
        if not (im.sha256 and path.is_file() and digest(path) == im.sha256):
            return None
    return scene


def _read_sizes(paths: list[Path], progress: Progress) -> dict[Path, tuple[int, int]]:
    """(width, height) of every image, decoding each so that unreadable files are caught before any work."""
    sizes = {}
    for i, path in enumerate(paths):
        if path.stat().st_size == 0:
            raise LangsurfError(f"{path}: empty (zero-byte) image file; remove or replace it")
        img = scene_folder.read_pixels(path)
        sizes[path] = (img.shape[1], img.shape[0])
        progress("read images", i + 1, len(paths))
    return sizes


def _check_imported(imported: ImportedScene, sizes: dict[Path, tuple[int, int]]) -> None:
    if len(imported.images) < 2:
        raise LangsurfError(f"{imported.image_dir}: only {len(imported.images)} posed image with its file; at least two are needed")
    for im in imported.images:
        cam = imported.cameras[im.camera]
        size = sizes.get(imported.image_dir / im.name)
        if size is not None and size != (cam.width, cam.height):
            raise LangsurfError(f"{imported.image_dir / im.name}: image is {size[0]}x{size[1]} but its camera says {cam.width}x{cam.height}")


@contextlib.contextmanager
def _workspace(data_dir: Path) -> Iterator[Path]:
    """A temporary folder inside DATA (same file system, so results move in by renaming), removed at the end."""
    try:
        remove_stale_temps(data_dir, ".langsurf-colmap.")
        work = Path(tempfile.mkdtemp(prefix=temp_prefix("langsurf-colmap"), suffix=".tmp", dir=data_dir))
    except OSError as e:
        raise LangsurfError(f"{data_dir}: cannot write into the scene folder ({e.strerror})") from e
    try:
        yield work
    finally:
        shutil.rmtree(work, ignore_errors=True)


@contextlib.contextmanager
def _pycolmap_quiet() -> Iterator[None]:
    """COLMAP logs every step to stderr; progress is the caller's, so only its errors are shown."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def _install(src: Path, dst: Path) -> None:
    """Move a finished folder from the workspace to DATA, replacing (and discarding) what was there."""
    if not src.exists():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    replace_folder(src, dst)


def _extract_and_match(database: Path, image_dir: Path, names: list[str], camera_mode: pycolmap.CameraMode,
                       camera_model: str, config: ColmapConfig, progress: Progress) -> None:
    progress("extract features", 0, 1)
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=names,
        camera_mode=camera_mode,
        reader_options=pycolmap.ImageReaderOptions(camera_model=camera_model),
        extraction_options=pycolmap.FeatureExtractionOptions(max_image_size=config.max_image_size, num_threads=config.threads),
        device=pycolmap.Device.cpu,
    )
    progress("extract features", 1, 1)
    matcher = config.matcher
    if matcher == "auto":
        matcher = "exhaustive" if len(names) <= EXHAUSTIVE_MAX_IMAGES else "sequential"
    progress(f"match features ({matcher})", 0, 1)
    match = {"exhaustive": pycolmap.match_exhaustive, "sequential": pycolmap.match_sequential, "spatial": pycolmap.match_spatial}[matcher]
    match(database, matching_options=pycolmap.FeatureMatchingOptions(num_threads=config.threads), device=pycolmap.Device.cpu)
    progress(f"match features ({matcher})", 1, 1)


def _sfm(data_dir: Path, image_files: list[Path], sizes: dict[Path, tuple[int, int]], config: ColmapConfig,
         work: Path, progress: Progress) -> ImportedScene:
    """Structure from motion; the largest model goes to work/sparse, its undistorted twin to work/undistorted."""
    image_dir = data_dir / "images"
    names = [p.relative_to(image_dir).as_posix() for p in image_files]
    single = config.single_camera
    distinct = sorted(set(sizes.values()))
    if single is None:
        single = len(distinct) == 1
    elif single and len(distinct) > 1:
        shown = ", ".join(f"{w}x{h}" for w, h in distinct[:4])
        raise LangsurfError(f"{image_dir}: images of different sizes ({shown}) cannot share one camera; use --per-image-camera")
    database = work / "database.db"
    camera_mode = pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.PER_IMAGE
    _extract_and_match(database, image_dir, names, camera_mode, config.camera_model, config, progress)
    models = work / "models"
    models.mkdir()
    progress(f"register images ({config.mapper})", 0, len(names))
    if config.mapper == "global":
        options = pycolmap.GlobalPipelineOptions(num_threads=config.threads)
        options.mapper.global_positioning.use_gpu = False
        options.mapper.bundle_adjustment.ceres.use_gpu = False
        recs = pycolmap.global_mapping(database, image_dir, models, options=options)
    else:
        registered = [0]

        def initial_pair() -> None:
            registered[0] = 2
            progress(f"register images ({config.mapper})", registered[0], len(names))

        def next_image() -> None:
            registered[0] += 1
            progress(f"register images ({config.mapper})", min(registered[0], len(names)), len(names))

        recs = pycolmap.incremental_mapping(
            database, image_dir, models, options=pycolmap.IncrementalPipelineOptions(num_threads=config.threads),
            initial_image_pair_callback=initial_pair, next_image_callback=next_image,
        )
    rec = max(recs.values(), key=lambda r: r.num_reg_images(), default=None)
    if rec is None or rec.num_reg_images() < 2:
        raise LangsurfError(
            f"{image_dir}: structure from motion registered no images ({len(names)} photos); "
            "the photos need more texture and overlap (or try --matcher exhaustive)"
        )
    progress(f"register images ({config.mapper})", rec.num_reg_images(), len(names))
    check_focal_lengths(rec, image_dir)
    sparse = work / "sparse"
    sparse.mkdir()
    rec.write_binary(sparse)
    progress("undistort", 0, 1)
    registered_names = sorted(rec.images[i].name for i in rec.reg_image_ids())
    undistorted = colmap_model.undistort(sparse, image_dir, work / UNDISTORTED_DIR, registered_names)
    progress("undistort", 1, 1)
    cameras, images, xyz, rgb, err = colmap_model.convert(undistorted)
    return ImportedScene(
        "photos", cameras, images, work / UNDISTORTED_DIR / "images", xyz, rgb, err,
        found=len(names), mean_reprojection_error=colmap_model.mean_reprojection_error(rec),
    )


def check_focal_lengths(rec: pycolmap.Reconstruction, image_dir: Path) -> None:
    """Reject a model with an implausible focal length: global SfM can register every image with wrong poses."""
    lo, hi = FOCAL_RATIO_RANGE
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        ratio = cam.mean_focal_length() / max(cam.width, cam.height)
        if not lo <= ratio <= hi:
            raise LangsurfError(
                f"{image_dir}: SfM model rejected: image {im.name} got a focal length of {cam.mean_focal_length():.1f} px "
                f"({ratio:.3g}x its size, plausible {lo}x-{hi}x), so its poses are unreliable; try --mapper incremental"
            )


def _triangulate(imported: ImportedScene, config: ColmapConfig, work: Path, progress: Progress) -> ImportedScene:
    """Sparse points for known poses: SIFT matches triangulated by COLMAP with the poses and intrinsics fixed."""
    database = work / "triangulation.db"
    names = [im.name for im in imported.images]
    _extract_and_match(database, imported.image_dir, names, pycolmap.CameraMode.PER_IMAGE, "PINHOLE", config, progress)
    progress("triangulate", 0, 1)
    # The model must use the database's image and camera ids; each image keeps its own database camera.
    by_name = {im.name: im for im in imported.images}
    posed = work / "posed"
    db = pycolmap.Database.open(database)
    try:
        cameras, images = {}, []
        for row in db.read_all_images():
            im = by_name[row.name]
            cam = imported.cameras[im.camera]
            db_cam = db.read_camera(row.camera_id)
            db_cam.params = [cam.fx, cam.fy, cam.cx, cam.cy]
            db.update_camera(db_cam)
            cameras[row.camera_id] = cam
            images.append((row.image_id, dataclasses.replace(im, camera=row.camera_id)))
    finally:
        db.close()
    colmap_model.write_model(posed, cameras, images, binary=False)
    out = work / "triangulated"
    out.mkdir()
    rec = pycolmap.triangulate_points(
        colmap_model.read_reconstruction(posed), database, imported.image_dir, out,
        options=pycolmap.IncrementalPipelineOptions(num_threads=config.threads),
    )
    progress("triangulate", 1, 1)
    _, _, xyz, rgb, err = colmap_model.convert(rec)
    return dataclasses.replace(
        imported, points_xyz=xyz, points_rgb=rgb, points_error=err,
        mean_reprojection_error=colmap_model.mean_reprojection_error(rec),
    )


def _scene(imported: ImportedScene, data_dir: Path, work: Path, digest: Callable[[Path], str]) -> Scene:
    """The scene.h5 contents; an image folder inside the workspace is named by where it will be in DATA.

    Each image gets the digest of the file scene.h5 will point to (moving the workspace in keeps the bytes).
    """
    image_dir = imported.image_dir
    rel = image_dir.relative_to(work) if image_dir.is_relative_to(work) else Path(os.path.relpath(image_dir, data_dir))
    center, scale = scene_format.normalization_from_cameras(imported.images, imported.points_xyz)
    images = [dataclasses.replace(im, sha256=digest(image_dir / im.name)) for im in imported.images]
    return Scene(
        imported.cameras, images, imported.points_xyz, imported.points_rgb, imported.points_error,
        image_dir=rel.as_posix(), center=center, scale=scale, mean_reprojection_error=imported.mean_reprojection_error,
    )
