"""COLMAP models (binary or text), read with pycolmap.

Expected layout (the model may also sit directly in `sparse/`)::

    DATA/
      images/            the photos the model was made from (names as in images.txt / images.bin)
      sparse/0/          cameras.{bin,txt}, images.{bin,txt}, points3D.{bin,txt} (+ rigs, frames in COLMAP >= 3.12)

Pinhole cameras are imported as they are; a model with distorted cameras (SIMPLE_RADIAL, OPENCV, ...) is
undistorted with `pycolmap.undistort_images` into `work_dir/undistorted/{images,sparse/0}` first, so the scene
is pinhole. `export` writes any imported scene the same way, so that every scene can leave for another tool.
Registered images whose file is missing are skipped and counted.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap

from langsurf.errors import LangsurfError
from langsurf.formats.scene import Camera, PosedImage
from langsurf.importers import ImportedScene

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
MODEL_FILES = ("cameras", "images", "points3D")
EXPORT_MODEL_DIR = "sparse/0"  # the model's folder inside an undistorted/ folder, as graphdeco and COLMAP expect


def find_model(data_dir: Path) -> Path | None:
    """The model folder inside `data_dir` (sparse/0, else sparse), or None."""
    for folder in (data_dir / "sparse" / "0", data_dir / "sparse"):
        if all((folder / f"{n}.bin").is_file() for n in MODEL_FILES) or all((folder / f"{n}.txt").is_file() for n in MODEL_FILES):
            return folder
    return None


def input_files(data_dir: Path) -> list[Path]:
    """The model's files and the registered images that exist."""
    model_dir = find_model(data_dir)
    if model_dir is None:
        return []
    rec = read_reconstruction(model_dir)
    images = [data_dir / "images" / rec.images[i].name for i in rec.reg_image_ids()]
    return [p for p in model_dir.iterdir() if p.is_file()] + [p for p in images if p.is_file()]


def read_reconstruction(model_dir: Path) -> pycolmap.Reconstruction:
    try:
        return pycolmap.Reconstruction(model_dir)
    except (ValueError, RuntimeError, IndexError) as e:
        raise LangsurfError(f"{model_dir}: not a readable COLMAP model ({str(e).splitlines()[0]})") from e


def convert(rec: pycolmap.Reconstruction) -> tuple[list[Camera], list[PosedImage], np.ndarray, np.ndarray, np.ndarray]:
    """Cameras, registered images (sorted by name) and points of a pinhole reconstruction.

    Returns (cameras, images, points_xyz [P, 3], points_rgb [P, 3] uint8, points_error [P] f32).
    """
    camera_ids = sorted(rec.cameras)
    cameras = []
    for cid in camera_ids:
        cam = rec.cameras[cid]
        model = cam.model.name
        p = np.asarray(cam.params, dtype=np.float64)
        if model == "PINHOLE":
            fx, fy, cx, cy = p
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = p
            fy = fx
        else:
            raise LangsurfError(f"camera {cid} is {model}; only pinhole cameras can be imported without undistortion")
        cameras.append(Camera(model, int(cam.width), int(cam.height), float(fx), float(fy), float(cx), float(cy)))
    index = {cid: k for k, cid in enumerate(camera_ids)}
    images = []
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        pose = im.cam_from_world()
        images.append(PosedImage(im.name, index[im.camera_id], np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)))
    images.sort(key=lambda i: i.name)
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    err = np.array([p.error if p.has_error() else np.nan for p in pts], dtype=np.float32).reshape(-1)
    return cameras, images, xyz, rgb, err


def mean_reprojection_error(rec: pycolmap.Reconstruction) -> float:
    """Mean over all observations, in px; NaN when the points have no tracks (pycolmap would say 0)."""
    return rec.compute_mean_reprojection_error() if rec.compute_num_observations() else float("nan")


def undistort(model_dir: Path, image_dir: Path, out_dir: Path, image_names: list[str]) -> pycolmap.Reconstruction:
    """Undistort a model and its images to PINHOLE into out_dir/{images,sparse/0} (the layout graphdeco's
    convert.py leaves); return the new model."""
    pycolmap.undistort_images(out_dir, model_dir, image_dir, image_names=image_names, output_type="COLMAP")
    # Keep what langsurf and 3DGS tools read; drop the MVS workspace scaffolding.
    shutil.rmtree(out_dir / "stereo", ignore_errors=True)
    for script in out_dir.glob("run-colmap-*.sh"):
        script.unlink()
    model = out_dir / EXPORT_MODEL_DIR
    model.mkdir(parents=True)
    for f in (out_dir / "sparse").iterdir():
        if f.is_file():
            f.rename(model / f.name)
    return read_reconstruction(model)


def write_model(
    folder: Path,
    cameras: Mapping[int, Camera],  # COLMAP camera id -> pinhole camera
    images: Sequence[tuple[int, PosedImage]],  # (COLMAP image id, image whose .camera is a COLMAP camera id)
    points_xyz: np.ndarray | None = None,  # [P, 3]
    points_rgb: np.ndarray | None = None,  # [P, 3] uint8
    points_error: np.ndarray | None = None,  # [P] px, NaN where unknown
    binary: bool = True,
) -> None:
    """Write a COLMAP model (PINHOLE cameras, poses, points without tracks) to `folder`, binary or text."""
    folder.mkdir(parents=True, exist_ok=True)
    cams = [f"{cid} PINHOLE {c.width} {c.height} {_num(c.fx, c.fy, c.cx, c.cy)}" for cid, c in cameras.items()]
    rows = []
    for iid, im in images:
        qx, qy, qz, qw = pycolmap.Rotation3d(im.R).quat
        rows.append(f"{iid} {_num(qw, qx, qy, qz, *im.t)} {im.camera} {im.name}\n")  # an empty line: no 2D points
    xyz = np.zeros((0, 3)) if points_xyz is None else points_xyz
    rgb = np.zeros((len(xyz), 3), np.uint8) if points_rgb is None else points_rgb
    err = np.full(len(xyz), np.nan) if points_error is None else points_error
    pts = [f"{k + 1} {_num(*p)} {c[0]} {c[1]} {c[2]} {_num(e if np.isfinite(e) else -1.0)}" for k, (p, c, e) in enumerate(zip(xyz, rgb, err))]
    for name, lines in (("cameras", cams), ("images", rows), ("points3D", pts)):
        (folder / f"{name}.txt").write_text("".join(line + "\n" for line in lines))
    if binary:
        rec = read_reconstruction(folder)
        for name in MODEL_FILES:
            (folder / f"{name}.txt").unlink()
        rec.write_binary(folder)


def export(imported: ImportedScene, out_dir: Path) -> None:
    """out_dir/{images,sparse/0}: the scene as a pinhole COLMAP model beside its images, as graphdeco's convert.py
    leaves a folder, for tools that read that layout. Images not already in out_dir/images are hard-linked there
    (copied where the file system has no links)."""
    target = out_dir / "images"
    if imported.image_dir != target:
        for im in imported.images:
            dst = target / im.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(imported.image_dir / im.name, dst)
            except OSError:
                shutil.copyfile(imported.image_dir / im.name, dst)
    cameras = {k + 1: c for k, c in enumerate(imported.cameras)}
    images = [(i + 1, dataclasses.replace(im, camera=im.camera + 1)) for i, im in enumerate(imported.images)]
    write_model(out_dir / EXPORT_MODEL_DIR, cameras, images, imported.points_xyz, imported.points_rgb, imported.points_error)


def _num(*values: float) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def load(data_dir: Path, work_dir: Path) -> ImportedScene:
    """Import the COLMAP model of `data_dir` (see the module docstring for the layout)."""
    model_dir = find_model(data_dir)
    if model_dir is None:
        raise LangsurfError(f"{data_dir}: no COLMAP model (cameras, images, points3D .bin or .txt) in sparse/0 or sparse")
    image_dir = data_dir / "images"
    rec = read_reconstruction(model_dir)
    registered = [rec.images[i].name for i in rec.reg_image_ids()]
    present = [n for n in registered if (image_dir / n).is_file()]
    if any(rec.cameras[c].model.name not in PINHOLE_MODELS for c in rec.cameras) and present:
        out = work_dir / "undistorted"
        rec = undistort(model_dir, image_dir, out, present)
        image_dir = out / "images"
    cameras, images, xyz, rgb, err = convert(rec)
    images = [i for i in images if i.name in set(present)]
    return ImportedScene(
        "colmap", cameras, images, image_dir, xyz, rgb, err, skipped=len(registered) - len(present), found=len(registered),
        mean_reprojection_error=mean_reprojection_error(rec),
    )

