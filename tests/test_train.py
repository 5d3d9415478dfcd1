import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from langsurf.formats import checkpoint as ckpt_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.stages.train import TrainConfig, TrainPaths, run_train
from langsurf.training.common import view_order
from tests.scenes import make_tiny_scene

LANGSURF = [sys.executable, "-c", "from langsurf.cli.main import main; main()"]
# A schedule that densifies, splits, prunes and resets opacity within a few iterations.
FAST = ["--backend", "torch", "--densify-from", "4", "--densify-every", "4", "--densify-until", "30", "--opacity-reset-every", "16", "--sh-every", "8"]


@pytest.fixture
def tiny(tiny_scene: Path) -> Path:
    return tiny_scene


def test_tiny_scene_has_content(tiny: Path) -> None:
    image = cv2.imread(str(tiny / "images" / "v00.png"))
    assert image.shape == (48, 64, 3)
    assert image.std() > 10  # not a blank frame
    assert len(scene_format.read(tiny / "scene.h5").images) == 6


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.ply", "*.ckpt"))
    return dst


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*LANGSURF, *args], capture_output=True, text=True, timeout=300)


def _train(*args: str) -> subprocess.CompletedProcess:
    return _cli("train", *args)


def test_short_run_lowers_loss_and_writes_ply(tiny: Path, tmp_path: Path) -> None:
    data = _copy(tiny, tmp_path / "s")
    losses: list[float] = []
    config = TrainConfig(iterations=40, backend="torch", densify_from=5, densify_every=5, densify_until=30, opacity_reset_every=0, sh_every=10, save_every=0)
    paths = TrainPaths(data / "scene.h5", data / "stage1.ply")
    first = run_train(paths, TrainConfig(iterations=1, backend="torch", save_every=0), force=True)
    result = run_train(paths, config, lambda task, done, total=None, **m: losses.append(m["loss"]), force=True)
    assert np.mean(losses[-2:]) < 0.7 * losses[0]
    assert result.train_psnr > first.train_psnr
    g = ply_format.read(data / "stage1.ply")
    assert len(g) == result.gaussians and g.sh_degree == 3
    assert g.provenance["result"]["iterations"] == 40
    assert result.test_views == 1 and result.train_views == 5  # view 0 held out (every 8th)
    assert ckpt_format.read(data / "stage1.ckpt").iteration == 40


def test_cpu_backend_on_one_thread_is_bit_reproducible(tiny: Path, tmp_path: Path) -> None:
    """With two threads the kernel's backward sums a Gaussian's gradient in an order that depends on how the
    threads met in the tile queue (a run of 300 iterations differed by 0.01 dB); on one thread it is fixed."""
    import torch

    data = _copy(tiny, tmp_path / "s")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for k in range(2):
            run_train(TrainPaths(data / "scene.h5", data / f"run{k}.ply"), TrainConfig(iterations=60, backend="cpu", densify_from=10, densify_every=10, save_every=0))
    finally:
        torch.set_num_threads(threads)
    a, b = ply_format.read(data / "run0.ply"), ply_format.read(data / "run1.ply")
    assert len(a) == len(b) and all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats"))


def test_view_order_is_a_permutation_per_epoch() -> None:
    order = [view_order(3, it, 5) for it in range(10)]
    assert sorted(order[:5]) == list(range(5)) and sorted(order[5:]) == list(range(5))
    assert order == [view_order(3, it, 5) for it in range(10)]


def test_rerun_is_up_to_date_unless_forced(tiny: Path, tmp_path: Path) -> None:
    data = _copy(tiny, tmp_path / "s")
    args = [str(data), "--iterations", "3", "--backend", "torch", "--json"]
    assert _train(*args).returncode == 0
    mtime = (data / "stage1.ply").stat().st_mtime_ns
    again = _train(*args)
    assert again.returncode == 0 and json.loads(again.stdout.splitlines()[-1])["up_to_date"] is True
    assert (data / "stage1.ply").stat().st_mtime_ns == mtime
    changed = _train(*args[:-1], "--seed", "1", "--json")  # another result to the same path only with --force
    assert "exists and was made with other inputs or options; pass --force" in _error(changed)
    assert (data / "stage1.ply").stat().st_mtime_ns == mtime
    forced = _train(*args, "--seed", "1", "--force")
    assert json.loads(forced.stdout.splitlines()[-1])["up_to_date"] is False


def test_sigkill_then_resume_matches_uninterrupted(tiny: Path, tmp_path: Path) -> None:
    a, b = _copy(tiny, tmp_path / "a"), _copy(tiny, tmp_path / "b")
    args = ["--iterations", "30", "--save-every", "3", "--quiet", *FAST]
    assert _train(str(a), *args).returncode == 0

    proc = subprocess.Popen([*LANGSURF, "train", str(b), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = b / "stage1.ckpt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if ckpt.is_file() and ckpt_format.read(ckpt).iteration >= 15:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (b / "stage1.ply").exists()
    killed_at = ckpt_format.read(ckpt).iteration
    assert 15 <= killed_at < 30

    resumed = _train(str(b), *args, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    ga, gb = ply_format.read(a / "stage1.ply"), ply_format.read(b / "stage1.ply")
    assert len(ga) == len(gb)
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"):
        np.testing.assert_allclose(getattr(gb, name), getattr(ga, name), rtol=1e-4, atol=1e-5)


def test_sigint_saves_checkpoint(tiny: Path, tmp_path: Path) -> None:
    data = _copy(tiny, tmp_path / "s")
    proc = subprocess.Popen([*LANGSURF, "train", str(data), "--iterations", "500", "--save-every", "0", *FAST], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None and proc.stderr.readline().startswith("train: 10/500")  # training has started
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    ck = ckpt_format.read(data / "stage1.ckpt")
    assert 0 < ck.iteration < 500
    assert not (data / "stage1.ply").exists()
    last = err.strip().splitlines()[-1]  # what the user reads: what was kept, how to continue
    assert f"interrupted: training stopped by SIGINT at iteration {ck.iteration} of 500" in last
    assert f"checkpoint saved to {data / 'stage1.ckpt'}" in last and "--resume" in last


def _error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def test_bad_inputs_via_cli(tiny: Path, tmp_path: Path) -> None:
    for command in ("train", "render"):
        message = _error(_cli(command, str(tmp_path / "nowhere"), *(["--out", str(tmp_path / "r")] if command == "render" else [])))
        assert f"{tmp_path / 'nowhere' / 'scene.h5'}: not found; run `langsurf colmap" in message

    data = _copy(tiny, tmp_path / "missing")
    (data / "images" / "v03.png").unlink()
    assert "images not found" in _error(_train(str(data), "--backend", "torch")) and "v03.png" in _error(_train(str(data)))

    data = _copy(tiny, tmp_path / "size")
    cv2.imwrite(str(data / "images" / "v02.png"), np.zeros((30, 40, 3), np.uint8))
    assert "image is 40x30 but its camera" in _error(_train(str(data)))

    other = make_tiny_scene(tmp_path / "other", width=80, height=60, views=2)  # another scene's scene.h5
    data = _copy(tiny, tmp_path / "wrong")
    shutil.copy(other / "scene.h5", data / "scene.h5")
    assert "another scene" in _error(_train(str(data)))

    data = _copy(tiny, tmp_path / "stage2")
    message = _error(_train(str(data), "--stage", "2"))
    assert "stage1.ply: not found" in message and "--stage 1` first" in message
    (data / "stage1.ply").write_bytes(b"ply")
    assert "stage1.ply" in _error(_train(str(data), "--stage", "2"))  # not a PLY: one line naming it

    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 12)
    assert "missing properties" in _error(_cli("render", str(tiny), "--ply", str(bad), "--out", str(tmp_path / "r")))


def test_resume_refuses_other_options(tiny: Path, tmp_path: Path) -> None:
    data = _copy(tiny, tmp_path / "s")
    assert _train(str(data), "--iterations", "2", "--backend", "torch").returncode == 0
    assert "other inputs or options" in _error(_train(str(data), "--iterations", "3", "--backend", "torch", "--resume"))
