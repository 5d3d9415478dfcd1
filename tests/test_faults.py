"""Issue 23: faults and hostile input never destroy a result, never hang, never run a checkpoint's code, and end
in one line on stderr with exit code 2. Each test fails on commit 8ac03ad (before the fixes).

The read-only and full-disk cases mount a read-only bind / a 3 MB tmpfs when the tests run as root, and skip
elsewhere. `fault_at_rename` makes the atomic writer fail at its rename, a full tmpfs makes it fail mid-write.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from langsurf import scene_folder
from langsurf.cli.main import main
from langsurf.errors import LangsurfError
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import checkpoint as ckpt_format
from langsurf.formats import common
from langsurf.formats import gaussians as ply_format
from langsurf.formats import hcam as hcam_format
from langsurf.formats import scene as scene_format
from langsurf.stages import colmap as colmap_stage
from langsurf.stages import fit_autoencoder as fit_stage
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder
from langsurf.stages.train import TrainConfig, TrainPaths, run_train

TRAIN = ["--backend", "torch", "--quiet"]


@pytest.fixture(scope="module")
def finished(tiny_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished scene folder: scene.h5, hcam.h5 with latents, autoencoder.h5, a 3-iteration stage1.ply/.ckpt."""
    data = tmp_path_factory.mktemp("finished") / "s"
    shutil.copytree(tiny_scene, data, ignore=shutil.ignore_patterns("*.ply", "*.ckpt"))
    run_extract_hcam(data, ExtractHcamConfig())
    run_fit_autoencoder(data, FitAutoencoderConfig(max_steps=50))
    run_train(TrainPaths(data / "scene.h5", data / "stage1.ply"), TrainConfig(iterations=3, backend="torch", save_every=0))
    return data


@pytest.fixture
def data(finished: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(finished, tmp_path / "d"))


def cli(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    """Run `langsurf ARGS` in this process: (exit code, stderr)."""
    capsys.readouterr()
    argv = sys.argv
    sys.argv = ["langsurf", *args]
    try:
        main()
        code = 0
    except SystemExit as e:
        code = int(e.code or 0)
    finally:
        sys.argv = argv
    return code, capsys.readouterr().err


def one_line_error(capsys: pytest.CaptureFixture, *args: str) -> str:
    """The one stderr line of a command that must fail with exit 2."""
    code, err = cli(capsys, *args)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, (code, err)
    return lines[-1]


def usage_error(capsys: pytest.CaptureFixture, *args: str) -> str:
    """typer's own range check: exit 2 with its usage box, returned as one line."""
    code, err = cli(capsys, *args)
    assert code == 2, (code, err)
    return " ".join(err.replace("│", " ").split())


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def temp_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if p.name.endswith(".tmp")]


# 1. train never replaces a result it did not make with the same inputs and options


def test_train_refuses_to_replace_another_ply(data: Path, tiny_scene: Path, capsys: pytest.CaptureFixture) -> None:
    shutil.copy(tiny_scene / "truth.ply", data / "stage1.ply")  # a PLY from elsewhere, in the graphdeco layout
    (data / "stage1.ckpt").unlink()
    before = snapshot(data)
    message = one_line_error(capsys, "train", str(data), *TRAIN, "--iterations", "2")
    assert "stage1.ply exists and was made by another tool" in message and "--force" in message and "--out" in message
    assert snapshot(data) == before


def test_train_refuses_other_options_over_a_trained_ply(data: Path, capsys: pytest.CaptureFixture) -> None:
    before = snapshot(data)
    message = one_line_error(capsys, "train", str(data), *TRAIN, "--iterations", "2")
    assert "with other inputs or options" in message and "--force" in message
    assert snapshot(data) == before
    assert cli(capsys, "train", str(data), *TRAIN, "--iterations", "2", "--force")[0] == 0
    assert ply_format.read_provenance(data / "stage1.ply")["result"]["iterations"] == 2


@pytest.mark.parametrize("value", ["-5", "0"])
def test_train_iterations_must_be_positive(data: Path, value: str, capsys: pytest.CaptureFixture) -> None:
    before = snapshot(data)
    assert "Invalid value for '--iterations': Input should be greater than or equal to 1" in usage_error(capsys, "train", str(data), *TRAIN, "--iterations", value, "--force")
    assert snapshot(data) == before
    with pytest.raises(LangsurfError, match="--iterations"):
        TrainConfig(iterations=int(value))


# 2. fit-autoencoder checks before it writes, and writes the pair together


def test_diverged_autoencoder_writes_nothing(data: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def diverge(model, *args, **kwargs) -> int:  # what --lr 1e30 did: weights full of NaN
        for p in model.parameters():
            p.data.fill_(float("nan"))
        return 1

    monkeypatch.setattr(fit_stage.ae_model, "train", diverge)
    before = snapshot(data)
    with pytest.raises(LangsurfError, match="diverged.*nothing was written"):
        run_fit_autoencoder(data, FitAutoencoderConfig(max_steps=5, force=True))
    assert snapshot(data) == before


def test_failed_hcam_write_keeps_the_old_pair(data: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = common._commit

    def fail_hcam(tmp: Path, path: Path) -> None:
        if path.name == scene_folder.HCAM:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(tmp, path)

    monkeypatch.setattr(common, "_commit", fail_hcam)
    before = snapshot(data)
    with pytest.raises(LangsurfError, match="hcam.h5: could not be written"):
        run_fit_autoencoder(data, FitAutoencoderConfig(max_steps=5, seed=1, force=True))
    assert snapshot(data) == before  # autoencoder.h5 too: both old
    assert not temp_files(data)


# 3, 12. every option is checked before any work


@pytest.mark.parametrize("args", [
    ["train", "--max-gaussians", "-1"], ["train", "--densify-every", "-5"], ["train", "--sh-degree", "7"], ["train", "--sh-degree", "-1"],
    ["train", "--sh-every", "-3"], ["train", "--seed", "-1"], ["train", "--downscale", "0"],
    ["fit-autoencoder", "--epochs", "-1"], ["fit-autoencoder", "--max-steps", "0"], ["fit-autoencoder", "--batch-size", "0"],
    ["fit-autoencoder", "--lr", "1e30"], ["render", "--downscale", "0"], ["synth", "--views", "100000"],
])  # fmt: skip
def test_out_of_range_options_are_refused_before_any_work(data: Path, args: list[str], capsys: pytest.CaptureFixture) -> None:
    before = snapshot(data)
    target = [str(data / "new")] if args[0] == "synth" else [str(data), "--force"] if args[0] != "render" else [str(data), "--out", str(data / "r")]
    err = usage_error(capsys, args[0], *target, *args[1:])
    assert f"Invalid value for '{args[1]}'" in err  # typer names the option and its range
    assert snapshot(data) == before


@pytest.mark.parametrize("args", [["train", *TRAIN, "--grad-threshold", "nan"], ["fit-autoencoder", "--lr", "nan"]])
def test_nan_options_are_refused(data: Path, args: list[str], capsys: pytest.CaptureFixture) -> None:
    before = snapshot(data)
    assert f"Invalid value for '{args[-2]}'" in usage_error(capsys, args[0], str(data), "--force", *args[1:])
    assert snapshot(data) == before


def test_config_dataclasses_check_their_options() -> None:
    for make, match in ((lambda: TrainConfig(grad_threshold=float("nan")), "--grad-threshold nan: must be a finite number"),
                        (lambda: TrainConfig(sh_degree=7), "--sh-degree 7: must be >= 0 and <= 3"),
                        (lambda: FitAutoencoderConfig(lr=float("nan")), "--lr nan: must be a finite number"),
                        (lambda: FitAutoencoderConfig(batch_size=0), "--batch-size 0: must be >= 1")):  # fmt: skip
        with pytest.raises(LangsurfError, match=match):
            make()


def test_views_with_a_superscript_digit(data: Path, capsys: pytest.CaptureFixture) -> None:
    message = one_line_error(capsys, "render", str(data), "--out", str(data / "r"), "--views", "²")
    assert "--views" in message


def test_render_out_naming_a_file(data: Path, capsys: pytest.CaptureFixture) -> None:
    (data / "r").write_text("mine")
    assert "is a file, not a folder" in one_line_error(capsys, "render", str(data), "--out", str(data / "r"), "--backend", "torch")
    assert (data / "r").read_text() == "mine"


# 4. a checkpoint is never overwritten by a fresh run


def test_rerun_without_resume_keeps_the_checkpoint(data: Path, capsys: pytest.CaptureFixture) -> None:
    (data / "stage1.ply").unlink()  # as after a SIGKILL: a checkpoint, no PLY
    before = snapshot(data)
    message = one_line_error(capsys, "train", str(data), *TRAIN, "--iterations", "3")
    assert "stage1.ckpt: a checkpoint of an earlier run exists" in message and "--resume" in message and "--force" in message
    assert snapshot(data) == before


# 5. a checkpoint cannot run code


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_crafted_pickle_checkpoint_does_not_run(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    marker = tmp_path / "pwned"
    with open(data / "stage1.ckpt", "wb") as f:
        pickle.dump({"format": ckpt_format.KIND, "x": _Payload(marker)}, f)
    with pytest.raises(LangsurfError, match="unreadable checkpoint"):
        ckpt_format.read(data / "stage1.ckpt")
    assert "unreadable checkpoint" in one_line_error(capsys, "train", str(data), *TRAIN, "--iterations", "3", "--resume")
    assert not marker.exists()


def test_checkpoint_round_trip_restores_the_rng(tmp_path: Path) -> None:
    import random

    import torch

    state = ckpt_format.rng_state()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    ck = ckpt_format.Checkpoint(1, 7, {"means": torch.zeros(2, 3)}, 0, {}, {"grad2d": None}, state, {"a": 1}, "k")
    ckpt_format.write(tmp_path / "c.ckpt", ck)
    back = ckpt_format.read(tmp_path / "c.ckpt")
    ckpt_format.set_rng_state(back.rng)
    assert torch.equal(torch.rand(3), expected[0]) and np.array_equal(np.random.rand(3), expected[1]) and random.random() == expected[2]
    assert back.iteration == 7 and back.config == {"a": 1}


# 6. a build lock left by a killed build does not hang the next run; the cache is keyed on the source


def test_stale_kernel_build_lock_does_not_hang(tmp_path: Path) -> None:
    from langsurf.splat import kernels

    if not kernels.available("ssim.cpp"):
        pytest.skip("no C++ compiler here")
    build_dir = kernels.build_directory("ssim.cpp", kernels._native_flags(), kernels._machine_key())
    (build_dir / "lock").touch()  # what torch leaves when its builder is killed
    code = "from langsurf.splat import kernels; kernels.extension('ssim.cpp'); print('loaded')"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and "loaded" in run.stdout, run.stderr
    assert f"removed {build_dir / 'lock'}: a build lock left by an interrupted build" in run.stderr
    assert not (build_dir / "lock").exists()


def test_kernel_cache_is_keyed_on_the_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from langsurf.splat import kernels

    before = kernels.build_directory("ssim.cpp", [], "k")
    shutil.copytree(kernels._CSRC, tmp_path / "csrc")
    with open(tmp_path / "csrc" / "ssim.cpp", "a") as f:
        f.write("\n// another checkout's kernel\n")
    monkeypatch.setattr(kernels, "_CSRC", tmp_path / "csrc")
    assert kernels.build_directory("ssim.cpp", [], "k") != before


# 7. a read-only folder is refused before any work


@pytest.fixture
def read_only(data: Path) -> Iterator[Path]:
    """`data` on a read-only bind mount (root), else with its folders chmod'ed read-only (skipped where that
    does not stop this user, i.e. root without mount)."""
    mounted = os.geteuid() == 0 and subprocess.run(["mount", "--bind", str(data), str(data)], capture_output=True).returncode == 0
    if mounted:
        if subprocess.run(["mount", "-o", "remount,ro,bind", str(data)], capture_output=True).returncode != 0:
            subprocess.run(["umount", str(data)])
            pytest.skip("cannot remount read-only here")
    else:
        for folder in [data, *(p for p in data.rglob("*") if p.is_dir())]:
            folder.chmod(0o555)
        try:
            (data / "probe").touch()
            pytest.skip("this user writes into read-only folders")
        except PermissionError:
            pass
    yield data
    if mounted:
        subprocess.run(["umount", str(data)])
    else:
        for folder in [data, *(p for p in data.rglob("*") if p.is_dir())]:
            folder.chmod(0o755)


@pytest.mark.parametrize("args", [
    ["train", *TRAIN, "--force"], ["extract-hcam", "--force"], ["fit-autoencoder", "--force"], ["colmap", "--force"],
])  # fmt: skip
def test_read_only_scene_folder(read_only: Path, args: list[str], capsys: pytest.CaptureFixture) -> None:
    before = snapshot(read_only)
    message = one_line_error(capsys, args[0], str(read_only), *args[1:])
    assert f"{read_only}: cannot write there" in message
    assert snapshot(read_only) == before


def test_read_only_output_folders(read_only: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for args in (["render", str(read_only), "--out", str(read_only / "r"), "--backend", "torch"],
                 ["query", str(read_only), "--text", "red", "--heatmaps", str(read_only / "h")],
                 ["synth", str(read_only / "new"), "--views", "2", "--width", "16", "--height", "16"]):  # fmt: skip
        message = one_line_error(capsys, *args)
        assert str(read_only) in message and ("cannot write there" in message or "could not be written" in message), message
    assert not (read_only / "r").exists() and not (read_only / "h").exists()


# 8. a full disk: one line naming the file and the free space, the old artifact intact


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[Path]:
    """A 3 MB tmpfs (root only)."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", str(mnt)])


def _fill(folder: Path) -> None:
    """Fill the file system of `folder` to the last byte."""
    with open(folder / "filler", "wb", buffering=0) as f:
        for block in (65536, 1):
            try:
                while f.write(b"\0" * block):
                    pass
            except OSError:
                pass


def _writers(data: Path) -> dict[str, tuple[Path, object]]:
    """Every artifact writer, writing over the artifact of a finished scene folder."""
    scene = scene_format.read(data / "scene.h5")
    hcam = hcam_format.read(data / "hcam.h5")
    ae = ae_format.read(data / "autoencoder.h5")
    ply = ply_format.read(data / "stage1.ply")
    ck = ckpt_format.read(data / "stage1.ckpt")
    image = np.full((48, 64, 3), 0.5)
    (data / "out").mkdir()
    (data / "out" / "old").write_text("old")
    return {
        "scene": (data / "scene.h5", lambda: scene_format.write(data / "scene.h5", scene)),
        "hcam": (data / "hcam.h5", lambda: hcam_format.write(data / "hcam.h5", hcam)),
        "autoencoder": (data / "autoencoder.h5", lambda: ae_format.write(data / "autoencoder.h5", ae)),
        "gaussians": (data / "stage1.ply", lambda: ply_format.write(data / "stage1.ply", ply)),
        "checkpoint": (data / "stage1.ckpt", lambda: ckpt_format.write(data / "stage1.ckpt", ck)),
        "png": (data / "images" / "v00.png", lambda: scene_folder.write_png(data / "images" / "v00.png", image)),
        "folder": (data / "out", lambda: _write_folder(data / "out")),
    }


def _write_folder(out: Path) -> None:
    with common.staged_folder(out, force=True) as folder:
        (folder / "big").write_bytes(b"\1" * (4 << 20))


WRITERS = ["scene", "hcam", "autoencoder", "gaussians", "checkpoint", "png", "folder"]


@pytest.fixture
def fault_at_rename(monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> int:
    """The atomic writer's rename fails with request.param (an errno)."""
    def fail(tmp: Path, path: Path) -> None:
        raise OSError(request.param, os.strerror(request.param))

    monkeypatch.setattr(common, "_commit", fail)
    monkeypatch.setattr(common.os, "replace", lambda *a: fail(Path(), Path()))  # staged_folder's rename too
    return request.param


@pytest.mark.parametrize("fault_at_rename", [errno.ENOSPC, errno.EIO], indirect=True)
@pytest.mark.parametrize("writer", WRITERS)
def test_every_writer_survives_a_failed_rename(data: Path, writer: str, fault_at_rename: int) -> None:
    path, write = _writers(data)[writer]
    before = snapshot(data)
    with pytest.raises(LangsurfError) as info:
        write()
    message = str(info.value)
    # a Gaussian PLY's provenance sidecar is written first, so the failure may name it
    names = [path.resolve() if writer == "folder" else path] + ([ply_format.provenance_path(path)] if writer == "gaussians" else [])
    assert "\n" not in message and any(message.startswith(f"{name}: could not be written") for name in names)
    assert os.strerror(fault_at_rename) in message and " free in " in message and "the previous file is unchanged" in message
    assert snapshot(data) == before and not temp_files(data)


@pytest.mark.parametrize("writer", WRITERS)
def test_every_writer_survives_a_full_disk(full_disk: Path, finished: Path, writer: str) -> None:
    data = Path(shutil.copytree(finished, full_disk / "d", ignore=shutil.ignore_patterns("images")))
    (data / "images").mkdir()
    shutil.copy(finished / "images" / "v00.png", data / "images")
    path, write = _writers(data)[writer]
    _fill(full_disk)
    before = snapshot(data)
    with pytest.raises(LangsurfError) as info:
        write()
    message = str(info.value)
    assert "\n" not in message and "could not be written (No space left on device)" in message and " free in " in message
    assert snapshot(data) == before and not temp_files(data)


@pytest.mark.parametrize("args, written", [
    (["extract-hcam", "--force"], ".hcam.parts"), (["fit-autoencoder", "--force", "--max-steps", "20"], "autoencoder.h5"),
])  # fmt: skip
def test_hcam_stages_on_a_full_disk(full_disk: Path, finished: Path, args: list[str], written: str) -> None:
    data = Path(shutil.copytree(finished, full_disk / "d"))
    _fill(full_disk)
    before = snapshot(data)
    run = subprocess.run([sys.executable, "-m", "langsurf.cli.main", args[0], str(data), "--quiet", *args[1:]], capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stderr  # was a segfault (139)
    assert run.stderr.startswith(f"error: {data / written}") and "(No space left on device); 0 bytes free" in run.stderr
    assert snapshot(data) == before and not temp_files(data)


def test_train_on_a_full_disk(full_disk: Path, finished: Path, capsys: pytest.CaptureFixture) -> None:
    data = Path(shutil.copytree(finished, full_disk / "d"))
    _fill(full_disk)
    before = snapshot(data)
    message = one_line_error(capsys, "train", str(data), *TRAIN, "--iterations", "2", "--save-every", "0", "--force")
    assert "stage1.ckpt: could not be written (No space left on device)" in message and "previous file is unchanged" in message
    assert snapshot(data) == before and not temp_files(data)


# 13. a damaged hcam.h5 names the way out


def test_damaged_hcam_says_force(data: Path, capsys: pytest.CaptureFixture) -> None:
    (data / "hcam.h5").write_bytes((data / "hcam.h5").read_bytes()[:1000])
    assert "--force" in one_line_error(capsys, "extract-hcam", str(data))
    assert cli(capsys, "extract-hcam", str(data), "--force", "--quiet")[0] == 0


# 14. temp files of killed runs are removed by the next run; a live one's stay


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temp_files_are_removed_by_the_next_write(data: Path, capsys: pytest.CaptureFixture) -> None:
    dead = data / f".stage1.ckpt.{_dead_pid()}-abc123.tmp"
    dead.write_bytes(b"\0" * 1000)  # a SIGKILL during a checkpoint save
    live = data / f".stage1.ckpt.{os.getpid()}-def456.tmp"  # a run writing now
    live.write_bytes(b"\0")
    colmap_dir = data / f".langsurf-colmap.{_dead_pid()}-x.tmp"
    colmap_dir.mkdir()
    code, err = cli(capsys, "train", str(data), *TRAIN, "--iterations", "2", "--save-every", "0", "--force")
    assert code == 0 and f"removed {dead}: a temp file left by an interrupted run" in err
    with colmap_stage._workspace(data):
        pass
    assert f"removed {colmap_dir}" in capsys.readouterr().err
    assert not dead.exists() and live.exists() and not colmap_dir.exists()
    live.unlink()
    assert not temp_files(data)


# 9, 10. hostile importer input


def _transforms(tiny_scene: Path, folder: Path, frames: list[str], **meta: object) -> Path:
    shutil.copytree(tiny_scene / "images", folder / "images")
    rows = [{"file_path": f"images/{name}", "transform_matrix": np.eye(4).tolist()} for name in frames]
    (folder / "transforms.json").write_text(json.dumps({"fl_x": 60.0, "w": 64, "h": 48, **meta, "frames": rows}))
    return folder


@pytest.mark.parametrize("frames, meta, expected", [
    (["v00.png", "v01.png", "v00.png"], {}, "frame 2 lists the image images/v00.png of frame 0 again"),
    (["v00.png", "v01.png"], {"cx": float("nan")}, "frame 0 cx = nan: must be a finite number"),
    (["v00.png", "v01.png"], {"fl_x": None, "camera_angle_x": 0}, "frame 0 camera_angle_x = 0: must be an angle"),
])  # fmt: skip
def test_bad_transforms_json(tiny_scene: Path, tmp_path: Path, frames: list[str], meta: dict, expected: str) -> None:
    data = _transforms(tiny_scene, tmp_path / "t", frames, **meta)
    # In a subprocess: the repeated frame was a SIGABRT inside COLMAP, which would end this test session.
    run = subprocess.run([sys.executable, "-m", "langsurf.cli.main", "colmap", str(data), "--from", "transforms", "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert expected in run.stderr and "langsurf-colmap" not in run.stderr
    assert not (data / "scene.h5").exists() and not list(data.glob(".*"))


def test_png_header_claiming_a_huge_image(tiny_scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import struct
    import zlib

    data = _transforms(tiny_scene, tmp_path / "t", ["v00.png", "v01.png"])
    png = (data / "images" / "v01.png").read_bytes()
    ihdr = struct.pack(">II", 100000, 100000) + png[24:29]  # the IHDR chunk's width, height, then depth..interlace
    (data / "images" / "v01.png").write_bytes(png[:16] + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)) + png[33:])
    message = one_line_error(capsys, "colmap", str(data), "--from", "transforms", "--quiet")
    assert message.startswith(f"error: {data / 'images' / 'v01.png'}: unreadable image")


@pytest.mark.parametrize("bad, message", [
    ("element vertex 24x94", "malformed PLY header line"),
    ("element vertex -5", "malformed PLY header line"),
    ("comment langsurf_format_version X", "format version must be a number"),
])
def test_a_damaged_gaussian_ply_header_is_one_line(tmp_path: Path, bad: str, message: str) -> None:
    """Issue 23 case 11: a damaged header is a LangsurfError naming the file, never a traceback or a silent read."""
    path = tmp_path / "stage1.ply"
    n = 4
    data = ply_format.GaussianData(*(np.zeros(s, np.float32) for s in ((n, 3), (n, 3), (n, 0, 3), (n,), (n, 3))),
                                   np.tile(np.float32([1, 0, 0, 0]), (n, 1)), {}, {})
    ply_format.write(path, data)
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    if bad.startswith("element"):
        lines[2] = bad
    else:
        lines = [line for line in lines if not line.startswith("comment")] + [bad]
    path.write_bytes(("\n".join(lines) + "\nend_header\n").encode() + body)
    with pytest.raises(LangsurfError, match=message):
        ply_format.read(path)
    path.write_bytes(raw[: len(raw) - 20])  # truncated vertex data
    with pytest.raises(LangsurfError, match="truncated"):
        ply_format.read(path)


def test_info_on_a_truncated_ply_is_an_error(tmp_path: Path, monkeypatch, capsys) -> None:
    """Issue 23 case 11: `info` on a half-truncated PLY used to exit 0 and report every vertex."""
    path = tmp_path / "stage1.ply"
    n = 50
    ply_format.write(path, ply_format.GaussianData(*(np.zeros(s, np.float32) for s in ((n, 3), (n, 3), (n, 0, 3), (n,), (n, 3))),
                                                   np.tile(np.float32([1, 0, 0, 0]), (n, 1)), {}, {}))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    monkeypatch.setattr(sys, "argv", ["langsurf", "info", str(path)])
    with pytest.raises(SystemExit) as exit_info:
        main()
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and "truncated" in err[0]
