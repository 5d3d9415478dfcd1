from pathlib import Path

import h5py
import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path, open_h5, staged_folder


def test_atomic_path_keeps_old_file_when_writer_fails(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert target.read_text() == "old"
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_path_replaces_on_success(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "a.txt"
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_open_h5_rejects_other_kind_and_version(tmp_path: Path) -> None:
    path = tmp_path / "x.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "langsurf.other"
        f.attrs["format_version"] = 1
    with pytest.raises(LangsurfError, match="expected a langsurf.scene"):
        with open_h5(path, "langsurf.scene", (1,)):
            pass
    with pytest.raises(LangsurfError, match="version 1 is not supported"):
        with open_h5(path, "langsurf.other", (2,)):
            pass


def test_open_h5_rejects_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "x.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "langsurf.scene"
        f["big"] = np.zeros(100000)
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(LangsurfError, match="not a readable HDF5"):
        with open_h5(path, "langsurf.scene", (1,)):
            pass


def test_atomic_path_gives_the_umask_mode(tmp_path: Path) -> None:
    import os

    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644


def test_staged_folder_replaces_only_on_success(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(LangsurfError, match="already exists and is not empty.*--force"):
        with staged_folder(out):
            pass
    with pytest.raises(RuntimeError):
        with staged_folder(out, force=True) as stage:
            (stage / "half.txt").write_text("half")
            raise RuntimeError("crash")
    assert sorted(tmp_path.iterdir()) == [out] and [p.name for p in out.iterdir()] == ["old.txt"]
    with staged_folder(out, force=True) as stage:
        assert stage.parent == tmp_path and not any(stage.iterdir())
        (stage / "new.txt").write_text("new")
    assert sorted(tmp_path.iterdir()) == [out] and [p.name for p in out.iterdir()] == ["new.txt"]
