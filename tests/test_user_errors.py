"""Bad input to the Gaussian model and the ONNX backends is a LangsurfError with a one-line message."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from langsurf.errors import LangsurfError
from langsurf.models import export
from langsurf.models.onnx_session import check_image
from langsurf.splat.gaussians import Gaussians, init_from_points


def _one_line(info: pytest.ExceptionInfo) -> str:
    message = str(info.value)
    assert message and "\n" not in message
    return message


def test_gaussians_unknown_parameter() -> None:
    with pytest.raises(LangsurfError) as info:
        Gaussians.from_tensors({"means": torch.zeros(2, 3), "colour": torch.zeros(2, 3)}, 0)
    assert "['colour']" in _one_line(info) and "means" in str(info.value)


def test_init_without_points_or_bounds() -> None:
    with pytest.raises(LangsurfError) as info:
        init_from_points(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), 0)
    assert "bounds" in _one_line(info)


@pytest.mark.parametrize("image", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32), np.zeros((4, 4, 4), np.uint8)])
def test_check_image(image: np.ndarray) -> None:
    with pytest.raises(LangsurfError) as info:
        check_image(image)
    assert str(list(image.shape)) in _one_line(info)


def test_export_check_reports_a_wrong_graph(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    import onnxruntime

    class WrongSession:  # stands in for ONNX Runtime running a graph that does not match the module
        def __init__(self, *args: object, **kwargs: object) -> None:
            pass

        def run(self, outputs: object, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
            return [feeds["x"] * 2.0]

    monkeypatch.setattr(onnxruntime, "InferenceSession", WrongSession)
    with pytest.raises(LangsurfError) as info:
        export._check(tmp_path / "vision.onnx", torch.nn.Identity(), (torch.ones(1, 3),), ["x"])
    assert _one_line(info).startswith("vision.onnx: ONNX Runtime differs from torch")
