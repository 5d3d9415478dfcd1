"""What every artifact shares: atomic writes, provenance attributes and checked opening of HDF5 files."""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py

from langsurf import __version__
from langsurf.errors import LangsurfError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed onto `path`, on failure removed.

    A crash or Ctrl-C therefore never leaves a half-written artifact, and an older artifact stays intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; an artifact gets the mode any new file would
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def staged_folder(out: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder beside `out`; on success it replaces `out`, on failure it is removed.

    The folder version of `atomic_path`. `out` must be absent or an empty folder, unless `force`: then what is
    there (file or folder) is deleted once the new folder has taken its place.
    """
    target = Path(out).resolve()  # "." has no name to put a stage beside
    if target.exists() and not force and (not target.is_dir() or any(target.iterdir())):
        raise LangsurfError(f"{out}: already exists and is not empty; choose another output folder or pass --force to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    stage.chmod(0o777 & ~_umask())  # mkdtemp makes it private; the result should be an ordinary folder
    try:
        yield stage
        replace_folder(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def replace_folder(src: Path, dst: Path) -> None:
    """Rename the folder `src` onto `dst` (same file system), deleting the file or folder that was at `dst`."""
    if not dst.exists():
        os.replace(src, dst)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", suffix=".old", dir=dst.parent))
    os.replace(dst, old / dst.name)
    os.replace(src, dst)
    shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_digest(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def provenance(inputs: Mapping[str, str] | None = None, options: Mapping[str, Any] | None = None) -> dict[str, str]:
    """Attributes recording who made an artifact from what: tool version, time, input digests, options.

    `inputs` maps a role ("scene", "images") to a content digest; `options` is any JSON-serialisable dict.
    """
    return {
        "tool": "langsurf",
        "tool_version": __version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "inputs": json.dumps(dict(inputs or {}), sort_keys=True),
        "options": json.dumps(dict(options or {}), sort_keys=True, default=str),
    }


def write_attrs(obj: h5py.Group | h5py.Dataset, attrs: Mapping[str, Any]) -> None:
    for key, value in attrs.items():
        obj.attrs[key] = value


@contextlib.contextmanager
def open_h5(path: str | os.PathLike, kind: str, supported_versions: tuple[int, ...]) -> Iterator[h5py.File]:
    """Open an artifact for reading and check it is `kind` in a supported version.

    Every problem (missing, not HDF5, truncated, another artifact kind, unknown version, missing dataset)
    becomes a LangsurfError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise LangsurfError(f"{path}: file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise LangsurfError(f"{path}: not a readable HDF5 file ({e.__class__.__name__}); it may be truncated, rerun the stage that writes it") from e
    with f:
        found = f.attrs.get("format")
        if found != kind:
            raise LangsurfError(f"{path}: expected a {kind} artifact, found {found or 'no format attribute'}")
        version = int(f.attrs.get("format_version", -1))
        if version not in supported_versions:
            raise LangsurfError(
                f"{path}: {kind} format version {version} is not supported by this langsurf "
                f"(supported: {', '.join(map(str, supported_versions))}); rerun the stage that writes it"
            )
        try:
            yield f
        except (KeyError, OSError, ValueError, TypeError) as e:
            raise LangsurfError(f"{path}: corrupt {kind} artifact ({e}); rerun the stage that writes it") from e


def read_json_attr(obj: h5py.Group | h5py.File, key: str) -> dict[str, Any]:
    raw = obj.attrs.get(key, "{}")
    return json.loads(raw)


def describe(group: h5py.Group, descriptions: Mapping[str, Mapping[str, str]]) -> None:
    """Put `descriptions` ({dataset path: {"convention": ..., "units": ...}}) on the datasets of `group` that exist,
    so that h5dump, h5py and `langsurf info` show what the numbers mean without the docs."""
    for name, attrs in descriptions.items():
        if name in group:
            write_attrs(group[name], attrs)
