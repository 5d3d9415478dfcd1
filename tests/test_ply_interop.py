"""Every PLY langsurf writes opens in Open3D and plyfile, with graphdeco's header layout and limits."""

import json
from pathlib import Path

import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats import mesh as mesh_format
from langsurf.formats import ply, pointcloud
from langsurf.formats.gaussians import GaussianData
from tests.ply_interop import check_header, check_readers


def _gaussians(n: int, degree: int, features: tuple[str, ...] = (), provenance: dict | None = None) -> GaussianData:
    rng = np.random.default_rng(n)
    k = (degree + 1) ** 2 - 1
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return GaussianData(f(n, 3), f(n, 3), f(n, k, 3), f(n), f(n, 3), f(n, 4), {name: f(n, 3) for name in features}, provenance or {})


def _training_provenance(images: int) -> dict:
    """What train records for a scene of `images` photos: one digest per image, options and the result."""
    digests = {f"images/IMG_{i:05d}.JPG": f"{i:064x}" for i in range(images)}
    return {"key": "ab" * 32, "inputs": {"scene": "cd" * 32, "images": digests}, "options": {"iterations": 7000},
            "result": {"iterations": 7000, "gaussians": 5, "timing": {"step": 0.1}}}


def test_every_kind_of_ply_opens_in_other_tools(tmp_path: Path) -> None:
    """Gaussians (SH 0 and 3, with features, provenance of 300 images), a point cloud and a mesh; Open3D is
    started once for all of them (its import takes seconds)."""
    files = {}
    for degree, features in ((0, ()), (3, ()), (3, ("lang", "ins"))):
        path = tmp_path / f"g{degree}{len(features)}.ply"
        ply_format.write(path, _gaussians(23, degree, features, _training_provenance(300)))
        files[path] = (23, 0)
    pts = ply.vertex_array({"x": np.arange(6, dtype=np.float32), "y": np.zeros(6, np.float32), "z": np.ones(6, np.float32),
                            "red": np.full(6, 200, np.uint8), "green": np.zeros(6, np.uint8), "blue": np.zeros(6, np.uint8),
                            "relevancy": np.linspace(0, 1, 6).astype(np.float32)})
    ply.write(tmp_path / "pc.ply", pts, comments=["relevancy: LERF relevancy of the text query"])
    ply.write(tmp_path / "mesh.ply", pts, faces=np.array([[0, 1, 2], [3, 4, 5]]))
    files |= {tmp_path / "pc.ply": (6, 0), tmp_path / "mesh.ply": (6, 2)}
    # what query --out and export-mesh write, through their own format modules
    xyz = np.random.default_rng(0).normal(size=(7, 3))
    pointcloud.write(tmp_path / "answer.ply", xyz, np.full((7, 3), 0.5), np.linspace(0, 1, 7))
    mesh_format.write(tmp_path / "tsdf.ply", mesh_format.Mesh(xyz.astype(np.float32), np.zeros((7, 3), np.uint8), np.array([[0, 1, 2], [4, 5, 6]])))
    files |= {tmp_path / "answer.ply": (7, 0), tmp_path / "tsdf.ply": (7, 2)}
    check_readers(files)
    back_mesh = mesh_format.read(tmp_path / "tsdf.ply")
    np.testing.assert_allclose(back_mesh.vertices, xyz.astype(np.float32))
    np.testing.assert_array_equal(back_mesh.triangles, [[0, 1, 2], [4, 5, 6]])
    back = ply.read_vertices(tmp_path / "pc.ply", ply.read_header(tmp_path / "pc.ply"))
    np.testing.assert_array_equal(back["relevancy"], pts["relevancy"])
    assert back.dtype["red"] == np.uint8


def test_provenance_of_300_images_stays_out_of_the_header(tmp_path: Path) -> None:
    prov = _training_provenance(300)
    path = tmp_path / "stage1.ply"
    ply_format.write(path, _gaussians(5, 3, provenance=prov))
    lines = check_header(path, 5)
    assert [line for line in lines if line.startswith("comment")] == [
        f"comment langsurf_format_version 1 provenance stage1.provenance.json sha256 {_sha(tmp_path / 'stage1.provenance.json')}"
    ]
    assert ply_format.read_provenance(path) == prov
    assert ply_format.read(path).provenance == prov


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_provenance_sidecar_missing_or_replaced_reads_as_unknown(tmp_path: Path) -> None:
    path = tmp_path / "stage1.ply"
    ply_format.write(path, _gaussians(5, 0, provenance={"key": "a"}))
    sidecar = ply_format.provenance_path(path)
    other = tmp_path / "other.ply"
    ply_format.write(other, _gaussians(5, 0, provenance={"key": "b"}))
    sidecar.write_bytes(ply_format.provenance_path(other).read_bytes())  # another run's sidecar
    assert ply_format.read_provenance(path) == {}
    sidecar.unlink()
    assert ply_format.read_provenance(path) == {}
    assert len(ply_format.read(path)) == 5


def test_reads_provenance_of_plys_written_before_the_sidecar(tmp_path: Path) -> None:
    path = tmp_path / "old.ply"
    ply_format.write(path, _gaussians(4, 0))
    raw = path.read_bytes().replace(b"element vertex", b"comment langsurf_provenance " + json.dumps({"key": "k"}).encode() + b"\nelement vertex", 1)
    path.write_bytes(raw)
    assert ply_format.read_provenance(path) == {"key": "k"}
    assert len(ply_format.read(path)) == 4


def test_writer_refuses_headers_other_tools_cannot_read(tmp_path: Path) -> None:
    pts = ply.vertex_array({"x": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="limits"):
        ply.write(tmp_path / "long.ply", pts, comments=["x" * 2000])
    with pytest.raises(ValueError, match="limits"):
        ply.write(tmp_path / "many.ply", pts, comments=["y" * 900] * 12)
    assert not list(tmp_path.iterdir())


def test_list_property_before_vertices_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "f.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
                     b"element vertex 1\nproperty float x\nend_header\n" + b"\3" + b"\0" * 16)
    with pytest.raises(LangsurfError, match="list properties"):
        ply.read_vertices(path, ply.read_header(path))
