"""query --out, remove, extract, insert on the hand-made field (tests/fields.py); SH and covariance rotation."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from langsurf.errors import LangsurfError
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats import pointcloud
from langsurf.models import autoencoder as ae
from langsurf.models.palette import PaletteEncoder
from langsurf.splat.gaussians import quat_to_rotmat
from langsurf.splat.sh import eval_sh
from langsurf.splat.transform import transform
from langsurf.stages.edit import EditConfig, EditPaths, InsertConfig, run_edit, run_insert
from langsurf.stages.query import Query3DConfig, Query3DPaths, run_query_3d
from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf.synth import ground_truth as gt
from tests.fields import OBJECTS, object_labels

RED_A, RED_B, BLUE, FLOOR = range(4)


def langsurf(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "langsurf.cli.main", *args], capture_output=True, text=True, timeout=120)


def test_query_out_writes_the_red_gaussians_as_a_point_cloud(field_folder: Path, tmp_path: Path) -> None:
    out, heat = tmp_path / "pc.ply", tmp_path / "heat.ply"
    r = run_query_3d(Query3DPaths(field_folder, out, heat), Query3DConfig("red"))
    labels = object_labels()
    assert r.count == int(np.isin(labels, [RED_A, RED_B]).sum()) == 250
    pts, rgb, relevancy = pointcloud.read(out)
    assert len(pts) == 250 and (relevancy > 0.5).all()
    assert np.abs(rgb.astype(int) - [219, 31, 31]).max() <= 1  # SH DC colour of (0.86, 0.12, 0.12)
    assert r.bbox[0][0] == pytest.approx(-1.2, abs=0.01) and r.bbox[1][0] == pytest.approx(1.2, abs=0.01)
    assert len(pointcloud.read(heat)[0]) == len(labels)


def test_query_instance_all_writes_one_ply_per_red_box(field_folder: Path, tmp_path: Path) -> None:
    r = run_query_3d(Query3DPaths(field_folder, tmp_path / "pc.ply"), Query3DConfig("red", instance="all"))
    assert r.instance_sizes == [150, 100]
    assert [p.name for p in r.files] == ["pc_0.ply", "pc_1.ply"]
    assert pointcloud.read(tmp_path / "pc_1.ply")[0][:, 0].min() > 0.7  # instance 1 is box B at x = +1


def test_query_cli_json_and_an_empty_answer(field_folder: Path, tmp_path: Path) -> None:
    r = langsurf("query", str(field_folder), "--text", "green", "--out", str(tmp_path / "none.ply"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1])["count"] == 0 and "nothing written" in r.stderr
    assert not (tmp_path / "none.ply").exists()


@pytest.mark.parametrize("args, message", [
    (["--text", "xyzzy", "--out", "x.ply"], "xyzzy"),
    (["--text", "red", "--out", "x.ply", "--instance", "7"], "--instance 7"),
])  # fmt: skip
def test_query_cli_bad_input_is_one_line_and_exit_2(field_folder: Path, tmp_path: Path, args: list[str], message: str) -> None:
    r = langsurf("query", str(field_folder), *[str(tmp_path / a) if a.endswith(".ply") else a for a in args])
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_query_out_before_stage_2(tmp_path: Path) -> None:
    with pytest.raises(LangsurfError, match="--stage 2"):
        run_query_3d(Query3DPaths(tmp_path, tmp_path / "pc.ply"), Query3DConfig("red"))


def test_remove_blue_deletes_it_and_keeps_the_rest(field_folder: Path, tmp_path: Path) -> None:
    before = ply_format.read(field_folder / "stage3.ply")
    r = run_edit(EditPaths(field_folder, tmp_path / "rest.ply"), EditConfig("blue"))
    after = ply_format.read(tmp_path / "rest.ply")
    assert r.selected == 120 and r.written == len(after) and set(after.features) == {"lang", "ins"}
    labels = object_labels()
    kept = {tuple(m) for m in after.means}
    survived = np.array([tuple(m) in kept for m in before.means])
    assert not survived[labels == BLUE].any()
    assert survived[labels == RED_A].all() and survived[labels == RED_B].all()
    assert survived[labels == FLOOR].mean() > 0.97  # the floor under the box is inside its hull only where it touches


def test_remove_one_of_two_red_boxes_by_instance(field_folder: Path, tmp_path: Path) -> None:
    r = run_edit(EditPaths(field_folder, tmp_path / "rest.ply"), EditConfig("red", instance="1"))
    after = ply_format.read(tmp_path / "rest.ply")
    assert r.instance == 1 and r.inside >= 100
    kept = {tuple(m) for m in after.means}
    survived = np.array([tuple(m) in kept for m in ply_format.read(field_folder / "stage3.ply").means])
    labels = object_labels()
    assert not survived[labels == RED_B].any() and survived[labels == RED_A].all() and survived[labels == BLUE].all()


def _removed(folder: Path, tmp_path: Path, config: EditConfig) -> tuple[np.ndarray, np.ndarray]:
    """([N] bool: `remove` deleted the Gaussian, [N] its ground-truth surface as bench/removal.py assigns it)."""
    before = ply_format.read(folder / "stage3.ply")
    run_edit(EditPaths(folder, tmp_path / "rest.ply"), config)
    kept = {tuple(m) for m in ply_format.read(tmp_path / "rest.ply").means}
    gone = np.array([tuple(m) not in kept for m in before.means])
    return gone, gt.surface_owners(before.means, gt.read_points(folder), q3.TAU)


def test_remove_red_takes_both_red_boxes_with_their_rim_and_keeps_the_rest(surface_field: Path, tmp_path: Path) -> None:
    gone, owner = _removed(surface_field, tmp_path, EditConfig("red"))
    assert gone[owner == 0].mean() >= 0.95 and gone[owner == 1].mean() >= 0.95
    assert 1 - gone[owner == 2].mean() >= 0.99 and 1 - gone[owner == gt.FLOOR].mean() >= 0.99


def test_remove_red_instance_takes_one_red_box_only(surface_field: Path, tmp_path: Path) -> None:
    gone, owner = _removed(surface_field, tmp_path, EditConfig("red", instance="best"))
    removed = sorted(gone[owner == k].mean() for k in (0, 1))
    assert removed[1] >= 0.95 and 1 - removed[0] >= 0.99
    assert 1 - gone[owner == 2].mean() >= 0.99 and 1 - gone[owner == gt.FLOOR].mean() >= 0.99


def test_remove_blue_leaves_the_red_box_under_a_stray_blue_fragment(surface_field: Path, tmp_path: Path) -> None:
    gone, owner = _removed(surface_field, tmp_path, EditConfig("blue"))
    assert gone[owner == 2].mean() >= 0.95
    assert 1 - gone[owner == 0].mean() >= 0.99 and 1 - gone[owner == gt.FLOOR].mean() >= 0.99


def test_the_rim_is_what_the_grown_hull_takes(surface_field: Path) -> None:
    fld = field_mod.read_field(surface_field)
    g, mask = fld.gaussians, field_mod.answer(fld, "red").mask
    red = np.isin(gt.surface_owners(g.means, gt.read_points(surface_field), q3.TAU), [0, 1])
    grown, bare = (q3.inside_object_hulls(g.means, g.log_scales, mask, margin_sigmas=m) for m in (q3.MARGIN_SIGMAS, 0.0))
    assert grown[red].mean() >= 0.95 > bare[red].mean()  # without the margin the rim at the boxes' feet survives


def test_extract_then_insert_places_the_object(field_folder: Path, tmp_path: Path) -> None:
    run_edit(EditPaths(field_folder, tmp_path / "blue.ply"), EditConfig("blue", keep_inside=True))
    obj = ply_format.read(tmp_path / "blue.ply")
    assert len(obj) >= 120 and np.abs(obj.means[:, 1] - 1.0).max() <= 0.21
    r = run_insert(field_folder / "stage3.ply", tmp_path / "blue.ply", tmp_path / "two_blue.ply", InsertConfig((0.0, -2.0, 0.0), (0.0, 0.0, 90.0), 1.0))
    merged = ply_format.read(tmp_path / "two_blue.ply")
    assert len(merged) == r.scene + r.inserted and r.dropped_features == []
    moved = merged.means[r.scene :]
    assert moved.mean(axis=0) == pytest.approx(obj.means.mean(axis=0) + [0, -2, 0], abs=1e-4)
    assert r.centre == pytest.approx((obj.means.mean(axis=0) + [0, -2, 0]).tolist(), abs=1e-4)


def test_transform_rotates_positions_covariances_and_sh_colours() -> None:
    rng = np.random.default_rng(0)
    n = 20
    means = rng.normal(size=(n, 3)).astype(np.float32)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    log_scales = rng.normal(-2, 0.5, size=(n, 3)).astype(np.float32)
    sh = rng.normal(size=(n, 16, 3)).astype(np.float32)
    r = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    t, s = np.array([0.5, -1.0, 2.0]), 1.7
    m2, q2, ls2, sh2 = transform(means, quats, log_scales, sh, r, t, s)
    assert m2 == pytest.approx(s * means @ r.T + t, abs=1e-5)

    def cov(q: np.ndarray, ls: np.ndarray) -> np.ndarray:
        rot = quat_to_rotmat(torch.as_tensor(q / np.linalg.norm(q, axis=1, keepdims=True), dtype=torch.float64)).numpy()
        return rot @ np.einsum("ni,nij->nij", np.exp(2 * ls.astype(np.float64)), np.tile(np.eye(3), (n, 1, 1))) @ rot.transpose(0, 2, 1)

    assert cov(q2, ls2) == pytest.approx(s * s * r @ cov(quats, log_scales) @ r.T, abs=1e-5)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    seen_after = eval_sh(3, torch.as_tensor(sh2, dtype=torch.float64), torch.as_tensor(d))
    seen_before = eval_sh(3, torch.as_tensor(sh, dtype=torch.float64), torch.as_tensor(d @ r))  # from R^T d
    assert seen_after.numpy() == pytest.approx(seen_before.numpy(), abs=1e-4)


def test_objects_table_matches_the_labels() -> None:
    assert len(object_labels()) == sum(spec[2] for spec in OBJECTS.values())


def _look_at(eye: np.ndarray, target: np.ndarray) -> torch.Tensor:
    """[4, 4] world-to-camera (OpenCV axes) of a camera at `eye` looking at `target`, z up."""
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    rot = np.stack([r, d, f])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, -rot @ eye
    return torch.as_tensor(m, dtype=torch.float32)


def test_inserted_object_renders_where_it_was_put(field_folder: Path, tmp_path: Path) -> None:
    from langsurf.splat.rasterize import RenderCamera, rasterize

    run_edit(EditPaths(field_folder, tmp_path / "blue.ply"), EditConfig("blue", keep_inside=True))
    r = run_insert(field_folder / "stage3.ply", tmp_path / "blue.ply", tmp_path / "moved.ply", InsertConfig((0.5, -2.5, 0.3), (0.0, 0.0, 45.0), 0.8))
    g = ply_format.read(tmp_path / "moved.ply")
    sl = slice(r.scene, None)  # the inserted Gaussians alone, so nothing of the scene occludes them
    expected = np.asarray(r.centre)
    k = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    for eye in ([4.0, 0.0, 2.0], [-3.0, -4.0, 1.5], [0.5, 2.0, 3.0]):
        view = _look_at(np.asarray(eye) + expected, expected)
        out = rasterize(torch.from_numpy(g.means[sl]), torch.from_numpy(g.quats[sl]), torch.from_numpy(np.exp(g.log_scales[sl])),
                        torch.sigmoid(torch.from_numpy(g.opacity_logits[sl])), torch.ones(r.inserted, 3), RenderCamera(view, k, 64, 48), backend="torch")
        alpha = out.alpha.detach().numpy()
        ys, xs = np.mgrid[0:48, 0:64] + 0.5
        centroid = np.array([(alpha * xs).sum(), (alpha * ys).sum()]) / alpha.sum()
        cam = view.numpy()[:3, :3] @ expected + view.numpy()[:3, 3]
        projected = (k.numpy() @ cam)[:2] / cam[2]
        assert np.linalg.norm(centroid - projected) < 2.0, (eye, centroid, projected)


def test_remove_and_insert_cli(field_folder: Path, tmp_path: Path) -> None:
    r = langsurf("remove", str(field_folder), "--text", "red", "--instance", "best", "--out", str(tmp_path / "rest.ply"), "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert summary["instance_sizes"] == [150, 100] and summary["selected"] in (150, 100)
    assert summary["written"] == len(ply_format.read(tmp_path / "rest.ply"))
    bad = langsurf("insert", str(field_folder), "--object", str(tmp_path / "rest.ply"), "--translate", "1,2", "--out", str(tmp_path / "x.ply"))
    assert bad.returncode == 2 and "--translate '1,2'" in bad.stderr and not (tmp_path / "x.ply").exists()


def test_remove_renders_before_and_after(tiny_scene: Path, palette_autoencoder, tmp_path: Path) -> None:
    data = tmp_path / "tiny"
    shutil.copytree(tiny_scene, data)
    g = ply_format.read(data / "truth.ply")
    enc = PaletteEncoder()
    words = ae.encode(palette_autoencoder, np.stack([enc.encode_text(w) for w in ("red", "blue")]).astype(np.float32))
    red = g.means[:, 0] > 0.2  # the Gaussians at x > 0.2 are "red", the rest "blue"
    g.features["lang"] = np.tile(np.where(red[:, None], words[0], words[1]), (1, 3)).astype(np.float32)
    ply_format.write(data / "stage2.ply", g)
    ae_format.write(data / ae_format.FILENAME, ae_format.Autoencoder(model=palette_autoencoder, encoder="palette"))
    r = run_edit(EditPaths(data, tmp_path / "rest.ply", render=tmp_path / "r"), EditConfig("red", views="0,3", backend="torch"))
    assert r.selected == red.sum() and [p.name for p in r.renders] == ["v00_before_after.png", "v03_before_after.png"]
    for p in r.renders:
        png = cv2.imread(str(p))
        assert png.shape == (48, 128, 3)
        assert np.abs(png[:, :64].astype(int) - png[:, 64:]).mean() > 1  # the removal shows
