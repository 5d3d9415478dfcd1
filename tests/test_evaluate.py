"""evaluate: every metric on inputs whose answers are computed by hand; the label formats it reads and refuses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats import pointcloud
from langsurf.models import relevancy as rel
from langsurf.stages.evaluate import EvaluateConfig, EvaluatePaths, polygon_mask, read_categories, read_label_file, run_evaluate
from tests.fields import object_labels

RED_A, RED_B, BLUE, FLOOR = range(4)


def _write_scannet_ply(path: Path, points: np.ndarray, labels: np.ndarray) -> None:
    """An ASCII PLY as ScanNet's *.labels.ply: x y z, colour, ushort label."""
    lines = ["ply", "format ascii 1.0", f"element vertex {len(points)}", "property float x", "property float y", "property float z",
             "property uchar red", "property uchar green", "property uchar blue", "property ushort label", "end_header"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f} 0 0 0 {lab}" for (x, y, z), lab in zip(points, labels)]
    path.write_text("\n".join(lines) + "\n")


def test_3d_scores_against_a_scannet_style_ply(field_folder: Path, tmp_path: Path) -> None:
    means = ply_format.read(field_folder / "stage3.ply").means.astype(np.float64)
    labels = object_labels()
    red = means[np.isin(labels, [RED_A, RED_B])]  # ground truth = the red Gaussians themselves: P = R = F = 1
    blue = means[labels == BLUE]
    far = blue + [0.0, 0.0, 5.0]  # half the blue ground truth is 5 m above anything: R = 0.5, P = 1, F = 2/3
    points = np.concatenate([red, blue, far])
    ids = np.r_[np.full(len(red), 5), np.full(240, 7)]
    _write_scannet_ply(tmp_path / "gt.labels.ply", points, ids)
    (tmp_path / "labels.tsv").write_text("id\traw_category\tcategory\n5\tred thing\tred\n7\tblue thing\tblue\n9\tgreen\tgreen\n")
    result = run_evaluate(EvaluatePaths(field_folder, tmp_path / "gt.labels.ply", tmp_path / "labels.tsv", csv=tmp_path / "t.csv"), EvaluateConfig())
    rows = {r["query"]: r for r in result.rows}
    assert set(rows) == {"red", "blue"}  # green has no labelled point
    assert (rows["red"]["precision"], rows["red"]["recall"], rows["red"]["fscore"]) == (1.0, 1.0, 1.0)
    assert rows["blue"]["recall"] == pytest.approx(0.5) and rows["blue"]["fscore"] == pytest.approx(2 / 3)
    assert rows["blue"]["floater_share"] == 0.0 and rows["blue"]["selected"] == 120
    assert result.overall["fscore"] == pytest.approx((1 + 2 / 3) / 2)
    assert (tmp_path / "t.csv").read_text().splitlines()[0].startswith("query,level,selected")
    assert "| overall |" in result.markdown()


def test_floater_share_counts_selected_points_far_from_the_category(field_folder: Path, tmp_path: Path) -> None:
    means = ply_format.read(field_folder / "stage3.ply").means.astype(np.float64)
    labels = object_labels()
    gt = means[labels == RED_A]  # box B's 100 red Gaussians are selected too but are 2 m from this ground truth
    pointcloud_path = tmp_path / "gt.ply"
    _write_scannet_ply(pointcloud_path, gt, np.zeros(len(gt), int))
    (tmp_path / "c.json").write_text(json.dumps(["red"]))
    row = run_evaluate(EvaluatePaths(field_folder, pointcloud_path, tmp_path / "c.json"), EvaluateConfig()).rows[0]
    assert row["floater_share"] == pytest.approx(100 / 250) and row["precision"] == pytest.approx(150 / 250)
    assert row["recall"] == 1.0


def test_square_mask_against_a_square_label(tmp_path: Path) -> None:
    gt = polygon_mask([[2, 2], [5, 2], [5, 5], [2, 5]], 10, 8)  # pixels 2..5 x 2..5: 16
    assert gt.sum() == 16 and gt[2:6, 2:6].all()
    pred = np.zeros((8, 10), bool)
    pred[2:6, 4:8] = True  # shifted right by 2: overlap 2 x 4 = 8, union 24
    assert rel.iou(pred, gt) == pytest.approx(8 / 24)
    label = {"info": {"name": "v.png", "width": 10, "height": 8},
             "objects": [{"category": "red", "segmentation": [[2, 2], [5, 2], [5, 5], [2, 5]], "bbox": [2, 2, 6, 6]},
                         {"category": "red", "segmentation": [[7, 0], [9, 0], [9, 1], [7, 1]], "bbox": [7, 0, 10, 2]}]}
    (tmp_path / "v.json").write_text(json.dumps(label))
    name, w, h, cats = read_label_file(tmp_path / "v.json")
    mask, boxes = cats["red"]
    assert (name, w, h, int(mask.sum()), boxes.shape) == ("v.png", 10, 8, 16 + 6, (2, 4))
    heat = np.zeros((8, 10))
    heat[0:2, 7:10] = 1.0  # the argmax after the box filter lies in the second red box
    assert rel.localisation_hit(heat, boxes, size=3) and not rel.localisation_hit(heat, boxes[:1], size=3)


@pytest.mark.parametrize("text, message", [
    ("name,id\nred,1\n", "neither JSON nor"),
    ('{"a": 3}', "expected a list of names"),
])  # fmt: skip
def test_categories_in_another_format(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "c.json").write_text(text)
    with pytest.raises(LangsurfError, match=message):
        read_categories(tmp_path / "c.json")
    (tmp_path / "c.tsv").write_text("name\tid\nred\t1\n")
    with pytest.raises(LangsurfError, match="id and category"):
        read_categories(tmp_path / "c.tsv")
    assert read_categories(_json(tmp_path, {"categories": ["red", "blue"]})) == {0: "red", 1: "blue"}
    assert read_categories(_json(tmp_path, {"3": "red"})) == {3: "red"}


def _json(tmp_path: Path, value: object) -> Path:
    (tmp_path / "ok.json").write_text(json.dumps(value))
    return tmp_path / "ok.json"


def test_point_cloud_without_label_is_one_line_and_exit_2(field_folder: Path, tmp_path: Path) -> None:
    pointcloud.write(tmp_path / "nolabel.ply", np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(4))
    (tmp_path / "c.json").write_text('["red"]')
    r = subprocess.run([sys.executable, "-m", "langsurf.cli.main", "evaluate", str(field_folder), "--points", str(tmp_path / "nolabel.ply"),
                        "--categories", str(tmp_path / "c.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "missing label" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
