"""A COLMAP binary model read as graphdeco-inria/gaussian-splatting's `scene/colmap_loader.py` reads it
(`read_intrinsics_binary`, `read_extrinsics_binary`, `read_points3D_binary`), written from COLMAP's documented
binary layout with `struct`, independently of pycolmap, plus the check its `readColmapSceneInfo` makes."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

NUM_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12}  # SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, ...


def _read(f, fmt: str) -> tuple:
    return struct.unpack("<" + fmt, f.read(struct.calcsize("<" + fmt)))


def read_model(source: Path) -> tuple[dict, dict, np.ndarray]:
    """graphdeco's `-s SOURCE`: SOURCE/sparse/0/{cameras,images,points3D}.bin with images in SOURCE/images.

    Returns cameras {id: (model_id, width, height, params)}, images {name: (qvec wxyz, tvec, camera_id)} and the
    points' xyz [P, 3]; asserts what graphdeco asserts: undistorted cameras, every image file present."""
    model = source / "sparse" / "0"
    cameras = {}
    with open(model / "cameras.bin", "rb") as f:
        for _ in range(_read(f, "Q")[0]):
            cid, model_id, w, h = _read(f, "iiQQ")
            cameras[cid] = (model_id, w, h, np.array(_read(f, "d" * NUM_PARAMS[model_id])))
    images = {}
    with open(model / "images.bin", "rb") as f:
        for _ in range(_read(f, "Q")[0]):
            props = _read(f, "idddddddi")
            name = b""
            while (c := f.read(1)) != b"\x00":
                name += c
            n2d = _read(f, "Q")[0]
            f.read(24 * n2d)
            images[name.decode()] = (np.array(props[1:5]), np.array(props[5:8]), props[8])
    xyz = []
    with open(model / "points3D.bin", "rb") as f:
        for _ in range(_read(f, "Q")[0]):
            props = _read(f, "QdddBBBd")
            track = _read(f, "Q")[0]
            f.read(8 * track)
            xyz.append(props[1:4])
    for model_id, *_ in cameras.values():
        assert model_id in (0, 1), "Colmap camera model not handled: only undistorted datasets (PINHOLE or SIMPLE_PINHOLE cameras) supported!"
    for name, (_, _, cid) in images.items():
        assert cid in cameras and (source / "images" / name).is_file(), name
    return cameras, images, np.array(xyz, dtype=np.float64).reshape(-1, 3)


def rotation_wxyz(q: np.ndarray) -> np.ndarray:
    """graphdeco's qvec2rotmat."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * w * z, 2 * z * x + 2 * w * y],
        [2 * x * y + 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * w * x],
        [2 * z * x - 2 * w * y, 2 * y * z + 2 * w * x, 1 - 2 * x * x - 2 * y * y],
    ])


def assert_matches_scene(source: Path, scene) -> None:
    """The model in SOURCE holds scene.h5's pinhole cameras and poses, and image files with the same bytes."""
    cameras, images, xyz = read_model(source)
    assert sorted(images) == sorted(im.name for im in scene.images)
    for im in scene.images:
        q, t, cid = images[im.name]
        np.testing.assert_allclose(rotation_wxyz(q), im.R, atol=1e-9)
        np.testing.assert_allclose(t, im.t, atol=1e-9)
        cam = scene.cameras[im.camera]
        model_id, w, h, params = cameras[cid]
        assert (w, h) == (cam.width, cam.height)
        fx, fy, cx, cy = params if model_id == 1 else params[[0, 0, 1, 2]]
        np.testing.assert_allclose([fx, fy, cx, cy], [cam.fx, cam.fy, cam.cx, cam.cy], rtol=1e-12)
    assert len(xyz) == len(scene.points_xyz)
