"""Writing files so that a reader never sees half of one, hashing them, reading JSON."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Create ``path`` by calling ``write(tmp)`` on a temporary file beside it, then renaming.

    The temporary name keeps ``path``'s suffix, so writers that choose a format by extension
    (``np.savez``, imageio) behave as they would on ``path``. On any failure the temporary file
    is removed and ``path`` is left as it was. Parent directories are created. The file gets
    the permissions the process's umask gives a newly created file.

    Parameters
    ----------
    path : path
        The file to create or replace.
    write : callable
        Writes the content to the path it is given.

    Returns
    -------
    pathlib.Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        # mkstemp creates the file for its owner only; give it the mode a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as handle:
            handle.write(text)

    return atomic_write(path, write)


def file_sha256(path: str | os.PathLike) -> str:
    """Return the SHA-256 hex digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_json(path: str | os.PathLike, what: str) -> object:
    """Return the JSON content of ``path``, naming ``what`` it is if it cannot be parsed.

    Raises
    ------
    ValueError
        ``"PATH: corrupt WHAT (reason)"`` for a file that is not valid JSON.
    """
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt {what} ({exc})") from exc
