"""What every artifact shares: atomic writes, provenance attributes and checked opening of HDF5 files."""

from __future__ import annotations

import contextlib
import datetime
import glob
import hashlib
import json
import os
import re
import shutil
import sys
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

    A crash or Ctrl-C therefore never leaves a half-written artifact, and an older artifact stays intact. Temp
    files of `path` left by a killed run are removed first (`remove_stale_temps`). An OSError while writing (a
    full disk, an I/O error, a read-only folder) becomes a LangsurfError naming the file and the free space.
    Given the temp path of an enclosing atomic_path, it yields that path itself (a writer called on it writes
    in place), so that two files can be published together.
    """
    path = Path(path)
    if path in _pending:  # the temp of an enclosing atomic_path: write into it, the enclosing one renames
        try:
            yield path
        except OSError as e:
            raise write_error(_pending[path], e) from e
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(path.parent, f".{path.name}.")
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.name), suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise write_error(path, e) from e
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; an artifact gets the mode any new file would
    _pending[tmp_path] = path
    try:
        yield tmp_path
        _commit(tmp_path, path)
    except OSError as e:
        tmp_path.unlink(missing_ok=True)
        raise write_error(path, e) from e
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    finally:
        del _pending[tmp_path]


_pending: dict[Path, Path] = {}  # temp path -> the artifact it becomes, while its atomic_path is open


def _commit(tmp: Path, path: Path) -> None:
    """The rename that publishes an artifact (the fault-injection point of tests/test_faults.py)."""
    os.replace(tmp, path)


def write_error(path: Path, e: OSError) -> LangsurfError:
    """The one-line error of a failed write of `path`: the cause, the free space there, what is left."""
    folder = next((p for p in [path.parent, *path.parent.parents] if p.exists()), Path("/"))
    free = shutil.disk_usage(folder).free
    kept = "the previous file is unchanged" if path.exists() else "nothing was written"
    return LangsurfError(
        f"{path}: could not be written ({_cause(e)}); {_size(free)} free in {folder}; {kept}. "
        "Free some space or choose a writable folder, then rerun"
    )


def _cause(e: OSError) -> str:
    """The OS's reason; HDF5 raises an OSError without errno and the reason inside a long message."""
    found = re.search(r"errno = (\d+)", str(e))
    number = e.errno or (int(found.group(1)) if found else None)
    return os.strerror(number) if number else str(e).strip().splitlines()[0]


def check_writable(folder: str | os.PathLike) -> None:
    """Raise a LangsurfError now, before any work, if files cannot be created in `folder` (made if missing)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LangsurfError(f"{folder}: is a file, not a folder; choose another output folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(prefix=temp_prefix("write-test"), dir=folder):
            pass
    except OSError as e:
        raise LangsurfError(f"{folder}: cannot write there ({_cause(e)}); make it writable or choose another output folder") from e


def temp_prefix(name: str) -> str:
    # The writer's pid is in every temp name, so a later run can tell a killed run's leftovers from a live one's.
    return f".{name}.{os.getpid()}-"


def remove_stale_temps(folder: Path, prefix: str) -> list[Path]:
    """Remove the temp files and folders `<prefix><pid>-*.tmp` in `folder` whose writing process is gone.

    Says so on stderr, and returns what it removed. Those of a live process (another run writing now) stay.
    """
    removed = []
    for p in folder.glob(f"{glob.escape(prefix)}*.tmp"):
        pid = p.name[len(prefix):].split("-", 1)[0]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
        print(f"removed {p}: a temp file left by an interrupted run (process {pid} is gone)", file=sys.stderr)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _size(n: float) -> str:
    for unit in ("bytes", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


@contextlib.contextmanager
def staged_folder(out: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder beside `out`; on success it replaces `out`, on failure it is removed.

    The folder version of `atomic_path`. `out` must be absent or an empty folder, unless `force`: then what is
    there (file or folder) is deleted once the new folder has taken its place.
    """
    target = Path(out).resolve()  # "." has no name to put a stage beside
    if target.exists() and not force and (not target.is_dir() or any(target.iterdir())):
        raise LangsurfError(f"{out}: already exists and is not empty; choose another output folder or pass --force to replace it")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(target.parent, f".{target.name}.")
        stage = Path(tempfile.mkdtemp(prefix=temp_prefix(target.name), suffix=".tmp", dir=target.parent))
    except OSError as e:
        raise write_error(target, e) from e
    stage.chmod(0o777 & ~_umask())  # mkdtemp makes it private; the result should be an ordinary folder
    try:
        yield stage
        replace_folder(stage, target)
    except OSError as e:
        shutil.rmtree(stage, ignore_errors=True)
        raise write_error(target, e) from e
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
        raise LangsurfError(f"{path}: not a readable HDF5 file ({e.__class__.__name__}); it may be truncated, rerun the stage that writes it with --force") from e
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
