"""`langsurf train --stage 2/3` on a tiny synthetic scene: the field learns the HCAM latents, the PLY carries
lang_*/ins_* properties, ablation flags switch terms off, stage 3 separates instances, bad inputs are one line
with exit code 2 and nothing written."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.training.common import data_to_gaussians
from langsurf.stages.train import run_train
from langsurf.training.loop import TrainPaths, run_stage
from langsurf.training.stage2 import GEOMETRY_PARAMS, Stage2, Stage2Config
from langsurf.training.stage3 import Stage3, Stage3Config, initial_instances

W, H = 160, 120


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic scene through stage 1: 8 views at 160x120 on a 120-degree arc (neighbour views within
    30 degrees), three objects."""
    from langsurf.stages.colmap import ColmapConfig, run_colmap
    from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
    from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder
    from langsurf.synth import SynthConfig, generate
    from langsurf.training.stage1 import Stage1, TrainConfig

    data = tmp_path_factory.mktemp("lang") / "scene"
    generate(data, SynthConfig(seed=0, views=8, width=W, height=H, objects=3, arc=120.0, supersample=1))
    run_colmap(data, ColmapConfig(source="colmap"))
    run_extract_hcam(data, ExtractHcamConfig())
    run_fit_autoencoder(data, FitAutoencoderConfig(max_steps=300))
    run_stage(Stage1(TrainConfig(iterations=150)), TrainPaths(data / "scene.h5", data / "stage1.ply"))
    return data


def _stage2(data: Path, **options) -> Stage2:
    return Stage2(Stage2Config(**options))


def _paths(data: Path, out: str, **more) -> TrainPaths:
    return TrainPaths(data / "scene.h5", data / out, **more)


def _latent_error(data: Path, ply: Path) -> float:
    """Mean over the training views of the rendered latents' L2 error against hcam.h5's (all levels)."""
    spec = _stage2(data)
    setup = spec.setup(_paths(data, "stage2_unused.ply", previous=data / "stage1.ply"))
    g = data_to_gaussians(ply_format.read(ply))
    if "lang" not in g.params:
        g.add_feature("lang", torch.zeros(len(g), 9))
    with torch.no_grad():
        return float(np.mean([float(spec._semantic(spec.render(g, v, 0).channels, v)[0]) for v in setup.train_views]))


@pytest.fixture(scope="module")
def stage2(scene: Path) -> Path:
    out = scene / "stage2.ply"
    r = run_stage(_stage2(scene, iterations=80), _paths(scene, "stage2.ply"))
    assert r.iterations == 80 and not r.up_to_date
    return out


def test_stage2_learns_the_latents_and_writes_lang_properties(scene: Path, stage2: Path) -> None:
    assert _latent_error(scene, stage2) < 0.5 * _latent_error(scene, scene / "stage1.ply")
    data = ply_format.read(stage2)
    assert data.features["lang"].shape[1] == 9
    header = stage2.read_bytes()[:8000].decode("latin-1")
    assert all(f"property float lang_{lv}_{i}\n" in header for lv in "sml" for i in range(3))
    prov = ply_format.read_provenance(stage2)
    assert prov["stage"] == 2 and prov["encoder"] == "palette"
    assert prov["inputs"]["autoencoder"] == prov["autoencoder"] and prov["inputs"]["stage1"]
    again = run_stage(_stage2(scene, iterations=80), _paths(scene, "stage2.ply"))
    assert again.up_to_date


def test_every_term_is_computed_and_the_ablations_switch_them_off(scene: Path) -> None:
    spec = _stage2(scene, iterations=1)
    setup = spec.setup(_paths(scene, "stage2_unused.ply", previous=scene / "stage1.ply"))
    g = spec.init_gaussians()
    view = next(v for v in setup.train_views if spec.neighbours[spec.index[v.name]])
    spec.loss(g, view, spec.render(g, view, 0), 0)
    assert set(spec.last_terms) == {"rgb", "lat", "sg", "s3d", "normal", "mv_geo", "mv_ncc"}
    assert all(np.isfinite(v) for v in spec.last_terms.values())
    for flag, gone in (("geometry", {"normal", "mv_geo", "mv_ncc"}), ("grouping", {"sg"}), ("spatial", {"s3d"})):
        ablated = _stage2(scene, iterations=1, **{flag: False})
        ablated.setup(_paths(scene, "stage2_unused.ply", previous=scene / "stage1.ply"))
        ablated.loss(g, view, ablated.render(g, view, 0), 0)
        assert set(ablated.last_terms) == set(spec.last_terms) - gone, flag


def test_semantic_terms_train_the_latents_not_the_geometry(scene: Path) -> None:
    """By default the latents render over the detached geometry: the semantic loss has no gradient on the
    geometry; with language_moves_geometry one shared pass gives it one."""
    grads = {}
    for joint in (False, True):
        spec = _stage2(scene, iterations=1, language_moves_geometry=joint)
        setup = spec.setup(_paths(scene, "stage2_unused.ply", previous=scene / "stage1.ply"))
        g = spec.init_gaussians()
        g.params["lang"].data.normal_(generator=torch.Generator().manual_seed(0))  # latents that differ: blending them depends on the geometry
        view = setup.train_views[0]
        lat, sg = spec._semantic(spec.render(g, view, 0).channels, view)
        (lat + sg).backward()
        grads[joint] = {k: 0.0 if g.params[k].grad is None else float(g.params[k].grad.abs().sum()) for k in ("means", "opacity_logits", "lang")}
    assert grads[False]["means"] == grads[False]["opacity_logits"] == 0.0 and grads[False]["lang"] > 0
    assert grads[True]["means"] > 0 and grads[True]["opacity_logits"] > 0 and grads[True]["lang"] == pytest.approx(grads[False]["lang"], rel=1e-4)


def test_langsplat_baseline_trains_only_the_latents_with_l1(scene: Path) -> None:
    out = scene / "stage2_langsplat.ply"
    spec = _stage2(scene, iterations=20, baseline="langsplat")
    run_stage(spec, _paths(scene, out.name, previous=scene / "stage1.ply"))
    assert set(spec.last_terms) == {"lat"}
    before, after = ply_format.read(scene / "stage1.ply"), ply_format.read(out)
    np.testing.assert_array_equal(before.means, after.means)
    np.testing.assert_array_equal(before.opacity_logits, after.opacity_logits)
    assert np.abs(after.features["lang"]).max() > 0
    assert set(spec.frozen) == set(GEOMETRY_PARAMS)


def test_initial_instances_take_the_l_level_first() -> None:
    lang = torch.arange(18.0).reshape(2, 9)  # s = 0..2, m = 3..5, l = 6..8
    torch.testing.assert_close(initial_instances(lang, 3), lang[:, 6:9])
    torch.testing.assert_close(initial_instances(lang, 6), torch.cat([lang[:, 6:9], lang[:, 3:6]], 1))
    assert initial_instances(lang, 11).shape == (2, 11) and float(initial_instances(lang, 11)[:, 9:].abs().sum()) == 0


def test_stage3_pushes_mask_features_apart(scene: Path, stage2: Path) -> None:
    out = scene / "stage3.ply"
    spec = Stage3(Stage3Config(iterations=60, dmin=1.0))
    setup = spec.setup(_paths(scene, "stage3.ply"))

    def icd(g) -> float:
        with torch.no_grad():
            return float(np.mean([float(spec.loss(g, v, spec.render(g, v, 0), 0)) for v in setup.train_views]))

    start = icd(spec.init_gaussians())
    run_stage(Stage3(Stage3Config(iterations=60, dmin=1.0)), _paths(scene, "stage3.ply"))
    data = ply_format.read(out)
    assert data.features["ins"].shape[1] == 3
    np.testing.assert_array_equal(data.features["lang"], ply_format.read(stage2).features["lang"])  # only ins trains
    assert icd(data_to_gaussians(data)) < 0.5 * start


def _fails(data: Path, config, match: str) -> None:
    with pytest.raises(LangsurfError, match=match) as e:
        run_train(TrainPaths(data / "scene.h5", data / f"stage{config.stage}.ply"), config)
    assert "\n" not in str(e.value)
    assert not (data / f"stage{config.stage}.ply").exists()


def test_bad_inputs_are_one_line_and_write_nothing(scene: Path, stage2: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare"
    shutil.copytree(scene, bare, ignore=shutil.ignore_patterns("stage*"))
    _fails(bare, Stage2Config(iterations=1), r"stage1.ply: not found; run `langsurf train .* --stage 1` first")
    shutil.copy2(scene / "stage1.ply", bare / "stage1.ply")
    with h5py.File(bare / "hcam.h5", "a") as f:  # drop the latents, as extract-hcam leaves it
        for key in f["images"]:
            for lv in "sml":
                del f["images"][key][f"latent_{lv}"]
    _fails(bare, Stage2Config(iterations=1), r"has no latents; run `langsurf fit-autoencoder")
    shutil.copy2(scene / "hcam.h5", bare / "hcam.h5")
    with h5py.File(bare / "autoencoder.h5", "a") as f:  # another autoencoder than the latents' one
        f.attrs["heldout_cosine"] = 0.5
    _fails(bare, Stage2Config(iterations=1), r"is not the autoencoder that made the latents")
    _fails(bare, Stage3Config(iterations=1), r"stage2.ply: not found; run `langsurf train .* --stage 2` first")
    shutil.copy2(stage2, bare / "stage2.ply")  # made with the scene's autoencoder, not this one
    shutil.copy2(scene / "hcam.h5", bare / "hcam.h5")
    _fails(bare, Stage3Config(iterations=1), r"is not the autoencoder that made the latents")


def test_cli_bad_input_exit_code(tmp_path: Path) -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "langsurf.cli.main", "train", str(tmp_path), "--stage", "2", "-q"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "stage1.ply: not found" in r.stderr, r.stderr


def test_query_heatmaps_from_the_field(scene: Path, stage2: Path, tmp_path: Path) -> None:
    import json

    from langsurf.models import relevancy as rel
    from langsurf.stages.query import QueryConfig, QueryPaths, run_query

    categories = json.loads((scene / "gt" / "scene.json").read_text())["categories"]
    gt = np.load(scene / "gt" / "category" / "view_000.npy")
    k = int(np.argmax([(gt == c).sum() for c in range(len(categories))]))  # the colour with the most pixels
    paths = QueryPaths(scene / "scene.h5", scene / "hcam.h5", tmp_path / "field", gaussians=stage2)
    r = run_query(paths, QueryConfig(text=categories[k], views="0"))
    summary = json.loads((tmp_path / "field" / "query.json").read_text())
    assert summary["source"] == "field" and summary["from"] == str(stage2)
    import cv2

    mask = cv2.imread(str(tmp_path / "field" / "view_000_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    assert mask.shape == (H, W) and r.rows[0]["max_relevancy"] > 0.5
    assert rel.iou(mask, gt == k) >= 0.5, rel.iou(mask, gt == k)
    hcam = run_query(QueryPaths(scene / "scene.h5", scene / "hcam.h5", tmp_path / "hcam"), QueryConfig(text=categories[k], views="0", source="hcam"))
    assert json.loads((tmp_path / "hcam" / "query.json").read_text())["source"] == "hcam" and hcam.rows[0]["level"] in "sml"


@pytest.mark.slow
def test_cli_stage2_stage3_and_field_query_end_to_end(scene: Path, tmp_path: Path) -> None:
    """The shell pipeline on the tiny scene: train --stage 2, --stage 3, then the field's heatmaps; a rerun is up to date."""
    import json
    import subprocess
    import sys

    data = tmp_path / "cli"
    shutil.copytree(scene, data, ignore=shutil.ignore_patterns("stage2*", "stage3*"))

    def run(*args: str) -> dict:
        r = subprocess.run([sys.executable, "-m", "langsurf.cli.main", *args, "--json", "-q"], capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout.strip().splitlines()[-1])

    s2 = run("train", str(data), "--stage", "2", "--iterations", "40")
    assert s2["iterations"] == 40 and (data / "stage2.ply").is_file()
    assert run("train", str(data), "--stage", "2", "--iterations", "40")["up_to_date"]
    run("train", str(data), "--stage", "3", "--iterations", "30")
    assert ply_format.read(data / "stage3.ply").features["ins"].shape[1] == 3
    q = run("query", str(data), "--text", "red", "--heatmaps", str(tmp_path / "heat"), "--views", "all")
    assert json.loads((tmp_path / "heat" / "query.json").read_text())["from"] == str(data / "stage3.ply") and q["views"] == 8


@pytest.mark.parametrize("stage, option, value, message", [
    (2, "--knn", "0", "Invalid value for '--knn'"),
    (2, "--temperature", "0", "--temperature 0.0: must be > 0"),
    (2, "--lr-lang", "-1", "--lr-lang -1.0: must be > 0"),
    (2, "--latent-init", "random", "--latent-init must be one of lift, zeros, got 'random'"),
    (2, "--sg-weight", "-1", "Invalid value for '--sg-weight'"),
    (3, "--dmin", "-1", "--dmin -1.0: must be > 0"),
    (3, "--ins-width", "0", "Invalid value for '--ins-width'"),
])  # fmt: skip
def test_stage_2_and_3_options_out_of_range_are_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
                                                         stage: int, option: str, value: str, message: str) -> None:
    from tests.helpers import langsurf

    code, _, err = langsurf(monkeypatch, capsys, "train", str(tmp_path), "--stage", str(stage), option, value)
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, err
    assert list(tmp_path.iterdir()) == []


def test_lift_latents_is_each_gaussians_weighted_mean_of_the_latents_it_renders_onto() -> None:
    """Three small Gaussians before a 64x48 camera: one in the left half, one in the right half, one off-screen.
    Level s has segment A on the left and B on the right, level m one segment C over the image, level l none.
    The left one lifts to A (s) and C (m), the right one to B and C, the unseen one and level l to zeros."""
    from langsurf.scene_folder import View
    from langsurf.splat.gaussians import Gaussians
    from langsurf.splat.rasterize import RenderCamera
    from langsurf.training.segments import Segments
    from langsurf.training.stage2 import lift_latents

    w, h = 64, 48
    means = torch.tensor([[-0.5, 0.0, 3.0], [0.5, 0.0, 3.0], [9.0, 0.0, 3.0]])
    g = Gaussians.from_tensors({
        "means": means, "log_scales": torch.full((3, 3), float(np.log(0.05))), "quats": torch.tensor([[1.0, 0, 0, 0]] * 3),
        "opacity_logits": torch.full((3,), 2.0), "sh_dc": torch.rand(3, 1, 3), "sh_rest": torch.zeros(3, 0, 3),
    }, 0)  # fmt: skip
    camera = RenderCamera(torch.eye(4), torch.tensor([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]), w, h)
    a, b, c = torch.tensor([1.0, 0, 0]), torch.tensor([0, 1.0, 0]), torch.tensor([0, 0, 1.0])
    halves = torch.zeros(h, w, dtype=torch.int64)
    halves[:, w // 2 :] = 1
    seg = Segments(
        seg={"s": halves, "m": torch.zeros(h, w, dtype=torch.int64), "l": torch.full((h, w), -1, dtype=torch.int64)},
        latents={"s": torch.stack([a, b]), "m": c[None], "l": torch.zeros(0, 3)},
    )
    lang = lift_latents(g, [View("v", camera, torch.zeros(h, w, 3))], {"v": seg}, torch.zeros(3), "auto")
    assert lang.shape == (3, 9)
    torch.testing.assert_close(lang[0], torch.cat([a, c, torch.zeros(3)]), atol=1e-5, rtol=0)
    torch.testing.assert_close(lang[1], torch.cat([b, c, torch.zeros(3)]), atol=1e-5, rtol=0)
    assert torch.all(lang[2] == 0)
