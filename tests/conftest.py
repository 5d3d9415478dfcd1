"""Session-scoped synthetic scenes, each built once and shared by every test module that needs it.

A test that changes a scene copies it first (`shutil.copytree(scene, tmp_path / ...)`).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.scenes import make_tiny_scene


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 views of 64x48 rendered from 150 known Gaussians: scene.h5, images/, truth.ply."""
    return make_tiny_scene(tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="session")
def palette_autoencoder():
    """An autoencoder fitted on the palette encoder's colour words (tests/fields.py)."""
    from tests.fields import fit_palette_autoencoder

    return fit_palette_autoencoder()


@pytest.fixture(scope="session")
def field_folder(tmp_path_factory: pytest.TempPathFactory, palette_autoencoder) -> Path:
    """A scene folder with a hand-made stage3.ply (two red boxes, a blue one, a grey floor) and its autoencoder.h5."""
    from tests.fields import make_field

    return make_field(tmp_path_factory.mktemp("field"), palette_autoencoder)


@pytest.fixture(scope="session")
def surface_field(tmp_path_factory: pytest.TempPathFactory, palette_autoencoder) -> Path:
    """A scene folder with Gaussians on three boxes' faces and a floor, the rim at the boxes' feet, a stray blue
    fragment on a red box, and synth-style gt/points.ply (tests/fields.make_surface_field)."""
    from tests.fields import make_surface_field

    return make_surface_field(tmp_path_factory.mktemp("surface"), palette_autoencoder)
