"""langsurf synth: files, determinism, ground truth against the analytic geometry, COLMAP model, CLI."""

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from langsurf.cli.main import main
from langsurf.errors import LangsurfError
from langsurf.synth import COLOURS, SynthConfig, generate, rle_decode
from langsurf.synth.layout import ROOM_HALF
from tests.ply_interop import check_header
from langsurf.synth.texture import srgb_to_lab

SMALL = SynthConfig(seed=3, views=6, width=160, height=120)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "scene"
    generate(out, SMALL)
    return out


def _meta(scene: Path) -> dict:
    return json.loads((scene / "gt/scene.json").read_text())


def _pixel_rays(meta: dict, view: dict) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre [3] and world directions [H, W, 3] of the pixel-centre rays, scaled to unit camera z."""
    cam = meta["camera"]
    u, v = np.meshgrid(np.arange(cam["width"]) + 0.5, np.arange(cam["height"]) + 0.5)
    d = np.stack([(u - cam["cx"]) / cam["fx"], (v - cam["cy"]) / cam["fy"], np.ones_like(u)], axis=-1)
    return np.asarray(view["center"]), d @ np.asarray(view["R"])


def _backproject(scene: Path, meta: dict, k: int) -> np.ndarray:
    view = meta["views"][k]
    depth = np.load(scene / "gt/depth" / view["name"].replace(".png", ".npy"))
    centre, dirs = _pixel_rays(meta, view)
    return centre + depth[..., None] * dirs  # [H, W, 3] world points (the camera centre where depth is 0)


def _gt(scene: Path, kind: str, view: dict) -> np.ndarray:
    return np.load(scene / "gt" / kind / view["name"].replace(".png", ".npy"))


def test_files_present_and_consistent(scene: Path) -> None:
    meta = _meta(scene)
    names = [v["name"] for v in meta["views"]]
    assert names == [f"view_{k:03d}.png" for k in range(SMALL.views)]
    assert sorted(p.name for p in (scene / "images").iterdir()) == names
    for view in meta["views"]:
        img = cv2.imread(str(scene / "images" / view["name"]))
        assert img.shape == (SMALL.height, SMALL.width, 3)
        assert img.std() > 20  # textured, not blank
        depth, normal = _gt(scene, "depth", view), _gt(scene, "normal", view)
        instance, category = _gt(scene, "instance", view), _gt(scene, "category", view)
        assert depth.dtype == np.float32 and depth.shape == (SMALL.height, SMALL.width)
        assert normal.dtype == np.float32 and normal.shape == (SMALL.height, SMALL.width, 3)
        assert (depth > 0).all()  # closed room: every ray hits something
        ids = [i["category_id"] for i in meta["instances"]]
        assert (category == np.where(instance >= 0, np.asarray(ids)[instance], -1)).all()
        assert set(np.unique(instance)) - {-1} <= set(range(len(meta["instances"])))
    labelled = sorted(p.name for p in (scene / "gt/labels").iterdir())
    assert labelled == [f"view_{k:03d}.json" for k in range(0, SMALL.views, SMALL.label_every)]


def test_two_instances_share_a_colour_and_categories_are_named_colours(scene: Path) -> None:
    meta = _meta(scene)
    cats = [i["category"] for i in meta["instances"]]
    assert max(cats.count(c) for c in cats) >= 2
    assert set(meta["categories"]) == set(cats) and set(cats) <= set(COLOURS)
    for inst in meta["instances"]:
        assert meta["categories"][inst["category_id"]] == inst["category"]
        assert tuple(inst["rgb"]) == COLOURS[inst["category"]]


def test_deterministic_and_seed_dependent(tmp_path: Path) -> None:
    tiny = SynthConfig(seed=5, views=2, width=48, height=32)
    a, b = generate(tmp_path / "a", tiny), generate(tmp_path / "b", tiny)
    for rel in ("images/view_000.png", "images/view_001.png", "gt/depth/view_001.npy", "gt/instance/view_000.npy",
                "sparse/0/images.txt", "sparse/0/points3D.txt", "gt/points.ply", "gt/labels/view_000.json"):
        assert (a.out_dir / rel).read_bytes() == (b.out_dir / rel).read_bytes(), rel
    c = generate(tmp_path / "c", SynthConfig(seed=6, views=2, width=48, height=32))
    assert [i.center for i in c.instances] != [i.center for i in a.instances]
    assert (c.out_dir / "images/view_000.png").read_bytes() != (a.out_dir / "images/view_000.png").read_bytes()


def _ray_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Nearest hit parameter t [N] of rays o + t d (d [N, 3]) with a sphere; inf where missed."""
    oc = o - c
    a, b, cc = np.sum(d * d, 1), 2 * d @ oc, oc @ oc - r * r
    disc = b * b - 4 * a * cc
    return np.where(disc >= 0, (-b - np.sqrt(np.clip(disc, 0, None))) / (2 * a), np.inf)


def _ray_box(o: np.ndarray, d: np.ndarray, c: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """Slab test in the box frame: entry parameter t [N]; inf where missed."""
    rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    ol, dl = rot.T @ (o - c), d @ rot
    with np.errstate(divide="ignore"):
        t1, t2 = (-size / 2 - ol) / dl, (size / 2 - ol) / dl
    near, far = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    return np.where(near <= far, near, np.inf)


def test_depth_equals_distance_to_the_geometry(scene: Path) -> None:
    meta = _meta(scene)
    checked = 0
    for k, view in enumerate(meta["views"]):
        depth, instance = _gt(scene, "depth", view), _gt(scene, "instance", view)
        centre, dirs = _pixel_rays(meta, view)
        for inst in meta["instances"]:
            m = instance == inst["id"]
            if inst["primitive"] == "cylinder" or not m.any():
                continue
            c, size = np.asarray(inst["center"]), np.asarray(inst["size"])
            if inst["primitive"] == "sphere":
                t = _ray_sphere(centre, dirs[m], c, size[0] / 2)
                tol = 0.004 * size[0]  # tessellation of the sphere mesh
            else:
                t = _ray_box(centre, dirs[m], c, size, inst["yaw"])
                tol = 1e-4
            assert np.isfinite(t).mean() > 0.99
            err = np.abs(depth[m] - t)[np.isfinite(t)]  # t is z-depth: the directions have unit camera z
            assert np.quantile(err, 0.95) < tol  # (the mesh strays from the sphere at grazing rays)
            checked += 1
        # the room: every other hit lies on the floor or on a wall
        p = _backproject(scene, meta, k)[instance < 0]
        on_room = (np.abs(p[:, 2]) < 1e-3) | (np.abs(np.abs(p[:, :2]) - ROOM_HALF).min(1) < 1e-3)
        assert on_room.all()
    assert checked >= 2


def test_instance_pixels_reproject_into_their_object(scene: Path) -> None:
    meta = _meta(scene)
    for k, view in enumerate(meta["views"]):
        points, instance = _backproject(scene, meta, k), _gt(scene, "instance", view)
        for inst in meta["instances"]:
            p = points[instance == inst["id"]]
            lo, hi = np.asarray(inst["bounds"])
            assert ((p > lo - 2e-3) & (p < hi + 2e-3)).all()


def test_normals_are_unit_facing_the_camera_and_radial_on_spheres(scene: Path) -> None:
    meta = _meta(scene)
    for k, view in enumerate(meta["views"]):
        normal, instance = _gt(scene, "normal", view), _gt(scene, "instance", view)
        R = np.asarray(view["R"])
        _, dirs = _pixel_rays(meta, view)
        assert np.allclose(np.linalg.norm(normal, axis=-1), 1, atol=1e-4)
        assert (np.sum(normal * (dirs @ R.T), axis=-1) < 0).all()
        points = _backproject(scene, meta, k)
        for inst in meta["instances"]:
            m = instance == inst["id"]
            if inst["primitive"] == "sphere" and m.any():
                radial = points[m] - inst["center"]
                radial /= np.linalg.norm(radial, axis=1, keepdims=True)
                # (at grazing rays the tessellated sphere's face normal stands in for the radial one)
                assert (np.abs(normal[m] - radial @ R.T).max(1) < 1e-3).mean() > 0.97
        floor = (instance < 0) & (np.abs(points[..., 2]) < 1e-3) & (np.abs(points[..., :2]).max(-1) < ROOM_HALF - 0.01)
        assert np.abs(normal[floor] - R[:, 2]).max() < 1e-5  # world +z, in camera space


def test_colmap_model_holds_the_true_poses(scene: Path) -> None:
    meta = _meta(scene)
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    assert rec.num_images() == SMALL.views and rec.num_cameras() == 1
    cam = rec.cameras[1]
    assert cam.model == pycolmap.CameraModelId.PINHOLE
    assert np.allclose(cam.params, [meta["camera"][k] for k in ("fx", "fy", "cx", "cy")])
    by_name = {v["name"]: v for v in meta["views"]}
    for image in rec.images.values():
        pose = image.cam_from_world()
        truth = by_name[image.name]
        assert np.allclose(pose.rotation.matrix(), truth["R"], atol=1e-9)
        assert np.allclose(pose.translation, truth["t"], atol=1e-9)
    # the sparse points are visible surface points: each lies on the surface seen by some view
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    assert len(xyz) > 100
    lo, hi = np.asarray(meta["room"]["extent"])
    assert ((xyz > lo - 1e-3) & (xyz < hi + 1e-3)).all()


def test_sparse_points_lie_on_visible_surfaces(scene: Path) -> None:
    meta = _meta(scene)
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    view = meta["views"][0]
    R, t = np.asarray(view["R"]), np.asarray(view["t"])
    cam, depth = meta["camera"], _gt(scene, "depth", view)
    pc = xyz @ R.T + t
    u = np.floor(cam["fx"] * pc[:, 0] / pc[:, 2] + cam["cx"]).astype(int)
    v = np.floor(cam["fy"] * pc[:, 1] / pc[:, 2] + cam["cy"]).astype(int)
    inside = (pc[:, 2] > 0) & (u >= 0) & (u < cam["width"]) & (v >= 0) & (v < cam["height"])
    # at least the first view's own points (sampled at pixel centres) sit exactly on its depth map
    err = np.abs(depth[v[inside], u[inside]] - pc[inside, 2])
    assert (err < 1e-3).sum() >= 100


def test_labels_match_the_instance_maps(scene: Path) -> None:
    meta = _meta(scene)
    for path in sorted((scene / "gt/labels").iterdir()):
        labels = json.loads(path.read_text())
        instance = np.load(scene / "gt/instance" / path.name.replace(".json", ".npy"))
        assert labels["info"] == {"name": path.name.replace(".json", ".png"), "width": SMALL.width, "height": SMALL.height}
        visible = set(np.unique(instance)) - {-1}
        assert {o["instance"] for o in labels["objects"]} == visible
        for obj in labels["objects"]:
            mask = rle_decode(obj["rle"])
            assert (mask == (instance == obj["instance"])).all()
            assert obj["category"] == meta["instances"][obj["instance"]]["category"] and obj["area"] == mask.sum()
            ys, xs = np.nonzero(mask)
            assert obj["bbox"] == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
            poly = np.asarray(obj["segmentation"])
            assert len(poly) >= 3 and (poly.min(0) >= [xs.min(), ys.min()]).all() and (poly.max(0) <= [xs.max(), ys.max()]).all()


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    fields = [(line.split()[2], types[line.split()[1]]) for line in header.decode().splitlines() if line.startswith("property")]
    return np.frombuffer(body, dtype=fields)


def test_labelled_points(scene: Path) -> None:
    meta = _meta(scene)
    v = _read_ply(scene / "gt/points.ply")
    check_header(scene / "gt/points.ply", len(v))
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    normals = np.stack([v["nx"], v["ny"], v["nz"]], 1)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
    assert set(np.unique(v["instance"])) == {-1, *range(len(meta["instances"]))}
    for inst in meta["instances"]:
        m = v["instance"] == inst["id"]
        assert m.sum() > 500 and (v["label"][m] == inst["category_id"]).all()
        lo, hi = np.asarray(inst["bounds"])
        assert ((xyz[m] > lo - 1e-3) & (xyz[m] < hi + 1e-3)).all()
        # outward normals: away from the object's centre
        assert (np.sum((xyz[m] - inst["center"]) * normals[m], axis=1) > 0).all()
    assert (v["label"][v["instance"] < 0] == -1).all()


def test_object_pixels_keep_their_colour_name(scene: Path) -> None:
    """In the CIELAB a*b* plane, almost every object pixel is nearest to its own category's colour."""
    meta = _meta(scene)
    names = list(COLOURS)
    ab = np.array([srgb_to_lab(COLOURS[n])[1:] for n in names])
    from skimage.color import rgb2lab

    for view in meta["views"]:
        lab = rgb2lab(cv2.imread(str(scene / "images" / view["name"]))[:, :, ::-1])
        instance = _gt(scene, "instance", view)
        for inst in meta["instances"]:
            m = cv2.erode((instance == inst["id"]).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # no AA edges
            if m.sum() < 20:
                continue
            nearest = np.argmin(np.linalg.norm(lab[m][:, None, 1:] - ab[None], axis=-1), axis=1)
            assert (nearest == names.index(inst["category"])).mean() > 0.95, inst["category"]


def test_existing_folder_is_refused_and_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    tiny = SynthConfig(views=2, width=32, height=24)
    out = tmp_path / "s"
    generate(out, tiny)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(LangsurfError, match="not empty"):
        generate(out, tiny)
    generate(out, SynthConfig(seed=1, views=3, width=32, height=24), force=True)
    assert json.loads((out / "gt/scene.json").read_text())["config"]["seed"] == 1 and len(list((out / "images").iterdir())) == 3
    assert sorted(tmp_path.iterdir()) == [out]  # no temporary folders left beside it
    assert before  # the first run wrote files

    from langsurf.synth import render

    def boom(*args: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(render.Renderer, "render", boom)
    with pytest.raises(RuntimeError):
        generate(tmp_path / "t", tiny)
    assert sorted(tmp_path.iterdir()) == [out]


def _cli(capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch, *args: str) -> tuple[int, str, str]:
    """Run `langsurf synth ARGS` in-process through the real entry point: (exit code, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["langsurf", "synth", *args])
    with pytest.raises(SystemExit) as exit_info:
        main()
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def test_cli_summary_json_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "cli"
    code, stdout, stderr = _cli(capsys, monkeypatch, str(out), "--views", "2", "--width", "40", "--height", "30", "--seed", "2", "--json", "--quiet")
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["views"] == 2 and summary["objects"] == len(_meta(out)["instances"]) and summary["seconds"] > 0
    assert summary["categories"] == _meta(out)["categories"]
    assert stderr == ""  # --quiet
    code, _, stderr = _cli(capsys, monkeypatch, str(out), "--views", "2")
    assert code == 2
    assert stderr.strip() == f"error: {out}: already exists and is not empty; choose another output folder or pass --force to replace it"
    code, _, stderr = _cli(capsys, monkeypatch, str(tmp_path / "bad"), "--views", "1")
    assert code == 2 and "--views" in stderr and len(stderr.strip().splitlines()) == 1  # typer's range check, one line
    assert not (tmp_path / "bad").exists()
    code, _, stderr = _cli(capsys, monkeypatch, str(tmp_path / "bad"), "--width", "8")
    assert code == 2 and "--width 8" in stderr


# --- light and materials: presets and options -----------------------------------------------------------------


def test_presets_easy_is_the_default_and_options_are_checked() -> None:
    from langsurf.synth import preset_config

    assert preset_config("easy") == SynthConfig() and preset_config("easy", seed=4, ambient=None) == SynthConfig(seed=4)
    hard = preset_config("hard", views=3)
    assert (hard.ambient, hard.sun, hard.room, hard.pattern, hard.colours, hard.views) == (0.3, 0.75, "dark", "mixed", "all", 3)
    assert preset_config("hard", room="bright").room == "bright"
    for kwargs, message in [({"preset": "dim"}, "--preset 'dim'"), ({"room": "red"}, "--room 'red'"), ({"pattern": "dots"}, "--pattern 'dots'"),
                            ({"colours": "grey"}, "--colours 'grey'"), ({"ambient": 0.0, "sun": 0.0}, "--ambient 0.0 --sun 0.0")]:
        with pytest.raises(LangsurfError, match=message):
            preset_config(**kwargs).validate()


def test_hard_light_a_face_turned_away_gets_a_third_to_a_half_of_the_lit_face() -> None:
    from langsurf.synth import preset_config
    from langsurf.synth.layout import make_layout
    from langsurf.synth.render import Renderer

    for preset, low, high in (("easy", 0.6, 0.8), ("hard", 0.28, 0.5)):
        layout = make_layout(preset_config(preset, seed=0, views=2, width=32, height=24))
        renderer = Renderer(layout)
        floor = [s.kind for s in layout.surfaces].index("floor")
        toward = layout.light * [1, 1, 0] / np.linalg.norm(layout.light[:2])  # horizontal, towards the sun
        point = np.stack([2.0 * toward + [0, 0, 0.2]] * 3)  # past the objects on the sun's side: in full sun
        # a box's top, its side facing the sun and the side turned away, all with the floor's albedo
        rgb = renderer.shade_points(point, np.stack([[0, 0, 1], toward, -toward]), np.full(3, floor))
        linear = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4).mean(axis=1)
        assert low <= linear[2] / linear[0] < linear[2] / linear[1] <= high, preset


def test_patterns_paint_a_second_shade_and_glossy_objects_get_highlights(tmp_path: Path) -> None:
    from langsurf.synth import preset_config
    from langsurf.synth.layout import make_layout
    from langsurf.synth.texture import ValueNoise, object_albedo

    noise = ValueNoise(np.random.default_rng(0))
    lab = srgb_to_lab(COLOURS["orange"])
    p = np.random.default_rng(1).uniform(0, 2, (4000, 3)).astype(np.float32)
    cell = np.floor(p / 0.09).astype(int).sum(axis=1) % 2 == 1
    plain, checker = (object_albedo(noise, p, lab, pattern, -25.0) for pattern in ("plain", "checker"))
    y = lambda a: a @ [0.2126, 0.7152, 0.0722]  # noqa: E731
    assert np.allclose(plain[~cell], checker[~cell]) and (y(checker[cell]) < 0.6 * y(plain[cell])).mean() > 0.95

    out = tmp_path / "hard"
    generate(out, preset_config("hard", seed=6, views=2, width=80, height=60))
    meta = _meta(out)
    assert meta["config"]["room"] == "dark" and meta["light"] == {**meta["light"], "ambient": 0.3, "sun": 0.75, "specular": 0.4}
    instances = meta["instances"]
    assert {i["pattern"] for i in instances} - {"plain"} and any(i["glossy"] for i in instances)
    assert {"black", "white"} & set(meta["categories"])
    assert not any(i.glossy for i in make_layout(preset_config("hard", seed=6, views=2, specular=0.0)).instances)


def test_cli_preset_and_options(tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "hard"
    code, stdout, stderr = _cli(capsys, monkeypatch, str(out), "--views", "2", "--width", "40", "--height", "30", "--preset", "hard",
                                "--room", "bright", "--pattern", "checker", "--json", "--quiet")
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    config = _meta(out)["config"]
    assert summary["preset"] == "hard" and (config["room"], config["pattern"], config["ambient"]) == ("bright", "checker", 0.3)
    assert all(i.endswith(" checker") for i in summary["instances"])
    code, _, stderr = _cli(capsys, monkeypatch, str(tmp_path / "bad"), "--room", "red")
    assert code == 2 and stderr.strip() == "error: --room 'red': must be one of light, dark, bright" and not (tmp_path / "bad").exists()
