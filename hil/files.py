"""Writing files so that nothing is ever half-written: one file atomically, or a whole run's
files all or nothing. Output files get the permissions the umask gives (as `open` would), not
the 0600 of a temporary file."""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

from .errors import InputError, RunFailed


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once, at import (before any thread): os.umask can only be read by setting it, and two
# threads doing that at once (demo's parallel runs) could leave the process's umask at 0.
_UMASK = _read_umask()


def _umask() -> int:
    return _UMASK


def _umask_mode() -> int:
    """The mode `open` gives a new file."""
    return 0o666 & ~_umask()


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write `data` to `path` through a temporary file beside it, renamed over the target."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.absolute().parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise


def write_atomic_group(files: Mapping[Path, str | bytes]) -> None:
    """Several files, all or none: each goes to a temporary file beside it, and they are renamed
    only when every one is written."""
    tmps: list[str] = []
    try:
        for path, data in files.items():
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp",
                                           dir=path.absolute().parent)
            except OSError as exc:
                raise InputError(f"cannot write {path}: {exc.strerror}") from None
            tmps.append(tmp)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data.encode() if isinstance(data, str) else data)
            os.chmod(tmp, _umask_mode())
        for tmp, path in zip(tmps, files):
            os.replace(tmp, path)
    finally:
        for tmp in tmps:
            _unlink(tmp)


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


Writer = Callable[[Path], None]


def check_output_folder(out_dir: str | Path) -> None:
    """The checks `write_outputs` makes before writing, without writing: call it before a long
    run, so that a bad --out fails at once."""
    _missing_parents(Path(out_dir))


# A folder holding one of these at its top was written by x80hil: --out may replace it whole.
OUTPUT_MARKERS = ("run.json", "compare.json", "deploy.json", "plant.json", "optimum.json", "faults.json")


def _missing_parents(out: Path) -> list[Path]:
    if str(out) == "":
        raise InputError("output folder: the path is empty")
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} exists and is not a folder")
    if out.is_dir():
        if out.resolve() == Path.cwd().resolve():
            raise InputError(f"output folder {out} is the current folder: name a folder for the run")
        if any(out.iterdir()) and not any((out / m).is_file() for m in OUTPUT_MARKERS):
            raise InputError(f"output folder {out} is not empty and holds no x80hil output: "
                             "refusing to replace it")
    parent = out.absolute().parent
    missing = []
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"cannot write to {out}: {parent} is not a folder")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise InputError(f"cannot write to {out}: permission denied")
    return missing


def write_outputs(out_dir: str | Path, files: Mapping[str, Writer]) -> None:
    """Write a run's files all or nothing: each writer fills a file in a temporary folder beside
    out_dir, and only when every one succeeded does that folder replace out_dir whole (an
    earlier run's files never stay beside the new ones). Missing parent folders are made (and
    removed again if the write fails)."""
    out = Path(out_dir)
    missing = _missing_parents(out)
    made: list[Path] = []
    old: Path | None = None
    try:
        for folder in reversed(missing):
            folder.mkdir()
            made.append(folder)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.absolute().parent))
    except OSError as exc:
        _remove_empty(made)
        raise InputError(f"cannot write to {out}: {exc.strerror}") from None
    try:
        for name, writer in files.items():   # names may hold sub-folders: "pid/run.json"
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            writer(tmp / name)
        mode = _umask_mode()
        for name in files:
            os.chmod(tmp / name, mode)
        os.chmod(tmp, 0o777 & ~_umask())            # mkdtemp's 0700 -> what mkdir would give
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.absolute().parent))
            os.replace(out, old / out.name)
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        if old is not None and not out.exists() and (old / out.name).exists():
            os.replace(old / out.name, out)          # the earlier run comes back whole
            shutil.rmtree(old, ignore_errors=True)
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(made)
        if isinstance(exc, OSError):       # the disk, not the input: the run's output failed
            raise RunFailed(f"cannot write {out}: {exc}") from exc
        raise
    shutil.rmtree(tmp, ignore_errors=True)


def _remove_empty(folders: Iterable[Path]) -> None:
    for folder in reversed(list(folders)):
        try:
            folder.rmdir()
        except OSError:
            pass
