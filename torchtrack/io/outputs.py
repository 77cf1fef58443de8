"""Writing outputs: the one way every command writes a file or claims an output folder.

A file is written to a temporary file in its own folder and renamed over its name
(``os.replace``), so a reader, a crash or Ctrl-C finds the previous version or the new one,
never half of one. Where a file is wanted, a folder, a symbolic link or a device is refused
(never replaced, nor its target); missing parent folders are created. An ``OSError`` while
writing (a full disk, no permission, a read-only file system) becomes one ``InputError`` line
naming the file and saying what was kept (its previous version, or nothing).

An output folder is locked while a command writes into it (``claim_folder``): an exclusive
``fcntl.flock`` on ``FOLDER/.torchtrack.lock``, not waited for, so that a second run into the
same folder stops at once instead of interleaving its files with the first's. The lock is
released (and its file removed) when the command ends, however it ends; the kernel releases it
if the process dies.
"""
from __future__ import annotations

import fcntl
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from torchtrack.checks import InputError

LOCK_NAME = ".torchtrack.lock"
FILE_MODE = 0o644              # of every file written (mkstemp's temporary files are private: 0o600)


def file_target(path: str | Path) -> Path:
    """``path`` checked as a file to write or replace, its parent folders created; InputError if
    it is empty, a folder, a symbolic link or not a regular file (a device, a socket, a pipe)."""
    if not str(path).strip():
        raise InputError("an empty path where a file is to be written")
    path = Path(path)
    if path.is_symlink():
        raise InputError(f"{path}: is a symbolic link; name the file itself (its target is not replaced)")
    if path.is_dir():
        raise InputError(f"{path}: is a folder where a file is to be written")
    if path.exists() and not path.is_file():
        raise InputError(f"{path}: is not a regular file (a device, a socket or a pipe); it is not replaced")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot create its folder {path.parent} ({e.strerror})") from None
    return path


class WriteError(InputError):
    """A write the file system refused (disk full, no permission, ...); its message says what was kept."""


def write_failed(path: Path, err: OSError, existed: bool) -> WriteError:
    """The one line of a write that failed: the file, the reason and what was kept."""
    kept = "its previous version is kept" if existed else "nothing was written there"
    return WriteError(f"{path}: cannot write it ({err.strerror or err}); {kept}")


@contextmanager
def replacing(path: str | Path):
    """Yield a temporary path beside ``path`` (ending in the same suffix: OpenCV's FileStorage
    picks its format by it) for the caller to write; renamed over ``path`` if the block ends
    without an exception, removed otherwise. OSErrors become ``write_failed`` InputErrors."""
    path = file_target(path)
    existed = path.exists()
    tmp = None
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise write_failed(path, e, existed) from None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)


def write_bytes(path: str | Path, data: bytes | str, sync: bool = False) -> Path:
    """Write ``data`` (str: UTF-8) to ``path`` atomically; ``sync``: flushed to the disk before
    the rename (a file a crash must not lose, e.g. the track being saved)."""
    data = data.encode() if isinstance(data, str) else data
    with replacing(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            if sync:
                f.flush()
                os.fsync(f.fileno())
    return Path(path)


def write_image(path: str | Path, image: np.ndarray, params: list[int] | None = None) -> Path:
    """Write an image (encoded by OpenCV from ``path``'s suffix, as ``cv2.imwrite`` would)."""
    ok, buf = cv2.imencode(Path(path).suffix or ".png", image, params or [])
    if not ok:
        raise InputError(f"{path}: OpenCV cannot encode an image of this type ({Path(path).suffix})")
    return write_bytes(path, buf.tobytes())


@contextmanager
def file_storage(path: str | Path):
    """An OpenCV FileStorage (YAML or XML by the suffix) opened for writing on a temporary file,
    released and renamed over ``path`` when the block ends."""
    with replacing(path) as tmp:
        try:
            fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        except cv2.error as e:          # OpenCV's "Emitter is not available" and the like
            raise InputError(f"{path}: OpenCV cannot write it ({str(e).strip().splitlines()[-1]})") from None
        if not fs.isOpened():
            raise InputError(f"{path}: OpenCV cannot write it")
        try:
            yield fs
        finally:
            fs.release()


def output_folder(path: str | Path) -> Path:
    """Create (if needed) and return an output folder; InputError if ``path`` is empty, a file,
    or cannot be created."""
    if not str(path).strip():
        raise InputError("--out '': name an output folder")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file where an output folder is wanted")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out}: cannot create the output folder ({e.strerror})") from None
    return out


@contextmanager
def claim_folder(path: str | Path):
    """``output_folder(path)``, locked while the block runs (the module's docstring); yields
    the folder. InputError at once if another run holds it or the folder cannot be written."""
    folder = output_folder(path)
    lock = folder / LOCK_NAME
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, FILE_MODE)
        except OSError as e:
            raise InputError(f"{folder}: cannot write into this folder ({e.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise InputError(f"{folder}: another torchtrack run (process {holder}) is writing into this folder; "
                             f"wait for it to end or choose another output folder") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:      # removed by a run that ended between our open and our lock
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield folder
    finally:
        try:
            lock.unlink(missing_ok=True)      # while still held: a waiting run then opens a new file
        except OSError:
            pass                              # the folder became unwritable: the lock ends with its descriptor
        os.close(fd)
