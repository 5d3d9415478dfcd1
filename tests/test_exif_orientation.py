"""One rule for image orientation (COLMAP's: the EXIF orientation tag is ignored), in every stage."""

from pathlib import Path

from PIL import Image

from langsurf.formats import hcam as hcam_format
from langsurf.formats import scene as scene_format
from langsurf.importers import colmap_model
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
from langsurf.stages.train import TrainConfig, TrainPaths, run_train
from tests.scenes import make_tiny_scene

ROTATE_90 = 6  # EXIF orientation "rotate 90 CW to display": a viewer that applies it shows 48x64


def test_jpeg_with_orientation_tag_keeps_one_size_through_every_stage(tmp_path: Path) -> None:
    src = make_tiny_scene(tmp_path / "render")
    truth = scene_format.read(src / "scene.h5")
    data = tmp_path / "data"
    (data / "images").mkdir(parents=True)
    images = []
    for im in truth.images:
        name = Path(im.name).with_suffix(".jpg").name
        exif = Image.Exif()
        exif[0x0112] = ROTATE_90
        Image.open(src / "images" / im.name).convert("RGB").save(data / "images" / name, quality=95, exif=exif.tobytes())
        images.append((len(images) + 1, scene_format.PosedImage(name, 1, im.R, im.t)))
    assert Image.open(data / "images" / images[0][1].name).getexif()[0x0112] == ROTATE_90
    colmap_model.write_model(data / "sparse/0", {1: truth.cameras[0]}, images, truth.points_xyz, truth.points_rgb, truth.points_error)

    result = run_colmap(data, ColmapConfig())
    assert result.registered == len(images)
    scene = scene_format.read(data / "scene.h5")
    assert (scene.cameras[0].width, scene.cameras[0].height) == (64, 48)
    trained = run_train(TrainPaths(data / "scene.h5", data / "stage1.ply"), TrainConfig(iterations=1, backend="torch", save_every=0))
    assert (trained.width, trained.height) == (64, 48)
    run_extract_hcam(data, ExtractHcamConfig(max_image_size=0))
    assert {(im.width, im.height) for im in hcam_format.read(data / "hcam.h5").images} == {(64, 48)}
