"""`langsurf models` and `langsurf models export clip|sam` through the CLI, on tiny random checkpoints."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from langsurf.cli.main import app
from langsurf.errors import LangsurfError
from langsurf.models.onnx_clip import OnnxClipEncoder
from langsurf.models.onnx_sam import AutoMaskOptions, OnnxSamMaskGenerator
from langsurf.models.registry import BACKENDS
from tests import tiny_models as tm

needs_transformers = pytest.mark.skipif(not tm.HAS_TRANSFORMERS, reason="transformers not installed")


def _invoke(*args: str):
    """The app under CliRunner: a LangsurfError escapes as result.exception (main() maps it to exit 2)."""
    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if not tm.HAS_TRANSFORMERS:
        pytest.skip("transformers not installed")
    root = tmp_path_factory.mktemp("checkpoints")
    return {"clip": tm.save_tiny_clip(root / "clip"), "sam": tm.save_tiny_sam(root / "sam")}


def test_models_lists_every_backend() -> None:
    for args in (["models"], ["models", "list"]):
        result = _invoke(*args)
        assert result.exit_code == 0, result.output
        for kind, spec, _ in BACKENDS:
            assert f"--{kind} {spec}" in result.output
    result = _invoke("models", "list", "--json")
    listed = json.loads(result.output.strip().splitlines()[-1])["backends"]
    assert [(b["option"], b["spec"]) for b in listed] == [(f"--{k}", s) for k, s, _ in BACKENDS]


@needs_transformers
def test_export_clip(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "models" / "clip"
    result = _invoke("models", "export", "clip", "--from", str(checkpoints["clip"]), "--out", str(out),
                     "--input-size", "16x24", "--json", "--quiet")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["use with"] == f"--encoder onnx:{out}"
    assert {"file vision.onnx", "file text.onnx", "file tokenizer.json", "file config.json"} <= set(summary)
    assert float(summary["onnx vs torch vision.onnx"]) < 1e-4 and float(summary["onnx vs torch text.onnx"]) < 1e-4
    config = json.loads((out / "config.json").read_text())
    assert config["grid"] == [2, 3] and config["image_size"] == [16, 24] and config["source"] == str(checkpoints["clip"])
    features = OnnxClipEncoder(out).encode_image(tm.random_image(30, 40))
    assert features.shape == (config["embed_dim"], 2, 3)
    assert [p.name for p in out.parent.iterdir()] == ["clip"]  # no staging folder left behind
    again = _invoke("models", "export", "clip", "--from", str(checkpoints["clip"]), "--out", str(out))
    assert isinstance(again.exception, LangsurfError)  # main() turns it into exit 2, see below
    assert "already exists" in str(again.exception) and "--force" in str(again.exception)


@needs_transformers
def test_export_sam_force_replaces(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "sam"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    result = _invoke("models", "export", "sam", "--from", str(checkpoints["sam"]), "--out", str(out), "--force", "--quiet")
    assert result.exit_code == 0, result.output
    assert not (out / "stale.txt").exists()
    assert {"encoder.onnx", "decoder_context.onnx", "decoder_prompts.onnx", "decoder_masks.onnx",
            "config.json"} <= {p.name for p in out.iterdir()}
    options = AutoMaskOptions(points_per_side=4, pred_iou_thresh=-1.0, stability_score_thresh=0.0)
    masks = OnnxSamMaskGenerator(out, options).generate(tm.random_image(40, 50))
    assert all(m.shape == (40, 50) and m.dtype == bool for level in masks.values() for m in level)


@needs_transformers
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["bert", "--from", "CLIP"], "choose clip or sam"),
        (["clip", "--from", "EMPTY"], "cannot load a CLIP checkpoint"),
        (["clip", "--from", "NOWHERE"], "checkpoint folder not found"),
        (["sam", "--from", "CLIP"], "a 'clip' checkpoint, not SAM"),
        (["clip", "--from", "SAM"], "a 'sam' checkpoint, not CLIP"),
        (["clip", "--from", "CLIP", "--input-size", "20"], "multiples of the patch size 8"),
        (["clip", "--from", "CLIP", "--input-size", "big"], "--input-size 'big'"),
        (["sam", "--from", "SAM", "--input-size", "64"], "applies to clip only"),
        (["clip", "--from", "CLIP", "--quantize"], "--quantize applies to sam only"),
    ],
)
def test_export_bad_input(checkpoints: dict[str, Path], tmp_path: Path, args: list[str], message: str) -> None:
    (tmp_path / "empty").mkdir()
    names = {"CLIP": str(checkpoints["clip"]), "SAM": str(checkpoints["sam"]), "EMPTY": str(tmp_path / "empty"),
             "NOWHERE": str(tmp_path / "nowhere")}
    out = tmp_path / "out"
    result = _invoke("models", "export", *[names.get(a, a) for a in args], "--out", str(out))
    assert isinstance(result.exception, LangsurfError), result.output
    assert message in str(result.exception)
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_export_error_is_one_line_exit_2(tmp_path: Path) -> None:
    """Through the real entry point: one line on stderr, exit code 2 (also without transformers)."""
    result = subprocess.run(
        [sys.executable, "-c", "from langsurf.cli.main import main; main()", "models", "export", "clip",
         "--from", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "checkpoint folder not found" in lines[0] or "transformers package is not installed" in lines[0]
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir())
