"""LangSplat's autoencoder: architecture, the autoencoder.h5 format, and `fit-autoencoder` on a hand-drawn scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from langsurf.errors import LangsurfError
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import hcam as hcam_format
from langsurf.formats.common import file_digest
from langsurf.models.autoencoder import LangAutoencoder, loss_fn
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder
from tests.scenes import toy_scene


def test_architecture_is_langsplats() -> None:
    m = LangAutoencoder(512)
    linears = [(l.in_features, l.out_features) for l in m.encoder if isinstance(l, torch.nn.Linear)]
    assert linears == [(512, 256), (256, 128), (128, 64), (64, 32), (32, 3)]
    assert [l.num_features for l in m.encoder if isinstance(l, torch.nn.BatchNorm1d)] == [256, 128, 64, 32]
    linears = [(l.in_features, l.out_features) for l in m.decoder if isinstance(l, torch.nn.Linear)]
    assert linears == [(3, 16), (16, 32), (32, 64), (64, 128), (128, 256), (256, 256), (256, 512)]
    m.eval()
    x = torch.randn(5, 512)
    z, y = m.encode(x), m(x)
    assert z.shape == (5, 3) and y.shape == (5, 512)
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(5))
    torch.testing.assert_close(y.norm(dim=-1), torch.ones(5))


def test_loss_is_l2_plus_a_thousandth_of_one_minus_cos() -> None:
    a = torch.tensor([[1.0, 0.0]])
    b = torch.tensor([[0.0, 1.0]])
    assert float(loss_fn(a, b)) == pytest.approx(1.0 + 0.001 * 1.0)
    assert float(loss_fn(a, a)) == pytest.approx(0.0)


def test_format_round_trip_reproduces_outputs(tmp_path: Path) -> None:
    torch.manual_seed(0)
    m = LangAutoencoder(7).eval()
    m.encoder[1].running_mean += 0.5  # BatchNorm statistics must travel too
    ae_format.write(tmp_path / "autoencoder.h5", ae_format.Autoencoder(m, "palette", 0.97, {"features": "abc"}, {"epochs": 3}))
    r = ae_format.read(tmp_path / "autoencoder.h5")
    assert r.model.dim == 7 and r.encoder == "palette" and r.heldout_cosine == pytest.approx(0.97)
    assert r.inputs == {"features": "abc"} and r.options == {"epochs": 3}
    x = torch.randn(4, 7)
    with torch.no_grad():
        torch.testing.assert_close(r.model(x), m(x))


def test_read_rejects_other_artifacts(tmp_path: Path) -> None:
    hcam_format.write(tmp_path / "hcam.h5", hcam_format.Hcam("palette", "classic", 4, []))
    with pytest.raises(LangsurfError, match="expected a langsurf.autoencoder artifact"):
        ae_format.read(tmp_path / "hcam.h5")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("toy_ae")
    toy_scene(root, views=3)
    run_extract_hcam(root, ExtractHcamConfig(max_image_size=160))
    result = run_fit_autoencoder(root, FitAutoencoderConfig(max_steps=1500))
    return root, result


def test_fit_reconstructs_held_out_features(fitted) -> None:
    root, r = fitted
    assert r.heldout_segments >= 1 and r.train_segments + r.heldout_segments == r.segments
    assert r.heldout_cosine >= 0.95
    ae = ae_format.read(root / "autoencoder.h5")
    assert ae.heldout_cosine == pytest.approx(r.heldout_cosine)


def test_fit_writes_latents_that_decode_to_the_features(fitted) -> None:
    root, _ = fitted
    h = hcam_format.read(root / "hcam.h5")
    assert h.has_latents and h.autoencoder == file_digest(root / "autoencoder.h5")
    model = ae_format.read(root / "autoencoder.h5").model
    img = h.images[0]
    lat = img.latents["m"]
    np.testing.assert_allclose(np.linalg.norm(lat, axis=1), 1.0, rtol=1e-5)
    with torch.no_grad():
        decoded = model.decode(torch.from_numpy(lat)).numpy()
    cos = (decoded * img.features["m"]).sum(axis=1)
    assert np.median(cos) > 0.95


def test_fit_rerun_is_up_to_date_and_force_refits(fitted) -> None:
    root, _ = fitted
    assert run_fit_autoencoder(root, FitAutoencoderConfig(max_steps=1500)).up_to_date
    again = run_fit_autoencoder(root, FitAutoencoderConfig(max_steps=200, force=True))
    assert not again.up_to_date and again.epochs < 100


def test_fit_without_hcam_says_what_to_run(tmp_path: Path) -> None:
    toy_scene(tmp_path, views=1)
    with pytest.raises(LangsurfError, match="hcam.h5: not found; run `langsurf extract-hcam"):
        run_fit_autoencoder(tmp_path, FitAutoencoderConfig())
