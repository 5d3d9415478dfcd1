import json
import subprocess
import sys
from pathlib import Path

from langsurf.formats import scene as scene_format
from tests.test_scene_format import make_scene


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
    assert summary["arrays"]["images/R"] == "float64 [4, 3, 3]"
    assert summary["arrays"]["points/xyz"] == "float64 [7, 3]"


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
    assert "neither an HDF5 artifact nor a PLY" in r.stderr
