import json
import subprocess
import sys
from pathlib import Path

from langsurf.formats import scene as scene_format
from tests.helpers import make_scene


def langsurf(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "langsurf.cli.main", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def test_help_lists_commands() -> None:
    r = langsurf("--help")
    assert r.returncode == 0
    assert "info" in r.stdout


def test_info_reports_scene_contents(tmp_path: Path) -> None:
    path = tmp_path / "scene.h5"
    scene_format.write(path, make_scene(n=4, points=7), options={"matcher": "exhaustive"})
    r = langsurf("info", str(path), "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["format"] == "langsurf.scene"
    assert summary["format_version"] == scene_format.FORMAT_VERSION
    assert summary["options"] == {"matcher": "exhaustive"}
    assert summary["arrays"]["images/R"]["type"] == "float64 [4, 3, 3]"
    assert "world-to-camera" in summary["arrays"]["images/R"]["convention"]
    assert "x right, y down, z forward" in summary["arrays"]["images/t"]["convention"]
    assert summary["arrays"]["images/camera"]["convention"].startswith("0-based index")
    assert summary["arrays"]["cameras/intrinsics"]["convention"].startswith("fx, fy, cx, cy")
    assert summary["arrays"]["cameras/distortion"]["convention"].startswith("OpenCV order k1, k2, p1, p2, k3")
    assert summary["arrays"]["points/xyz"] == {"type": "float64 [7, 3]", "convention": "sparse points in the world frame of the input poses",
                                               "units": "world units of the input poses"}
    assert summary["normalization"]["convention"].startswith("x_normalised = (x_world - center) * scale")
    people = langsurf("info", str(path))
    assert "images/R" in people.stdout and "world-to-camera rotation" in people.stdout


def test_info_lists_per_image_arrays_once(tmp_path: Path) -> None:
    from langsurf.formats import hcam as hcam_format
    from tests.helpers import hcam_image

    images = [hcam_image(f"{i}.png", m=2 + i % 3) for i in range(60)]
    hcam_format.write(tmp_path / "hcam.h5", hcam_format.Hcam("palette", "classic", 4, images, {"scene": "x"}, {}))
    r = langsurf("info", str(tmp_path / "hcam.h5"), "--json")
    arrays = json.loads(r.stdout.splitlines()[-1])["arrays"]
    assert arrays["images/*/seg_s"]["type"] == "int32 [1, 3] x 60" and "-1 = no segment" in arrays["images/*/seg_s"]["convention"]
    assert arrays["images/*/feat_l"]["type"] == "float16 [*, 4] x 60"
    people = langsurf("info", str(tmp_path / "hcam.h5"))
    assert max(map(len, people.stdout.splitlines())) < 200 and len(people.stdout.splitlines()) < 40


def test_info_on_gaussians_and_checkpoint(tmp_path: Path) -> None:
    import torch

    from langsurf.formats import checkpoint, gaussians
    from tests.helpers import gaussian_data

    data = gaussian_data(n=5, degree=3, features=("lang",))
    data.provenance = {"key": "k1", "options": {"iterations": 30}}
    gaussians.write(tmp_path / "stage1.ply", data)
    summary = json.loads(langsurf("info", str(tmp_path / "stage1.ply"), "--json").stdout.splitlines()[-1])
    assert summary["sh_degree"] == 3 and summary["gaussians"] == 5 and summary["features"] == {"lang": 3}
    assert summary["provenance"] == data.provenance
    assert "f_rest_0..44" in summary["vertex"]
    ckpt = checkpoint.Checkpoint(1, 30, {"means": torch.zeros(5, 3)}, 3, {}, {}, checkpoint.rng_state(), {"iterations": 30}, "k1")
    checkpoint.write(tmp_path / "stage1.ckpt", ckpt)
    r = langsurf("info", str(tmp_path / "stage1.ckpt"), "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert (summary["format"], summary["iteration"], summary["gaussians"], summary["key"]) == ("langsurf.checkpoint", 30, 5, "k1")
    assert summary["arrays"] == {"params/means": {"type": "float32 [5, 3]"}}


def test_info_on_ply_header(tmp_path: Path) -> None:
    path = tmp_path / "p.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n" + bytes(16))
    r = langsurf("info", str(path))
    assert r.returncode == 0, r.stderr
    assert "2 x [x, y]" in r.stdout


def test_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    missing = langsurf("info", str(tmp_path / "nope.h5"))
    assert missing.returncode == 2
    assert missing.stderr.strip() == f"error: {tmp_path / 'nope.h5'}: file not found"
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an artifact")
    r = langsurf("info", str(junk))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "neither an HDF5 artifact, a PLY file nor a training checkpoint" in r.stderr
