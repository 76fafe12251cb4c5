"""Atomic writes: whole files or none, with ordinary permissions."""

import os

import pytest

from sim.files import atomic_write, atomic_write_text, file_sha256


def test_written_file_gets_the_umask_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "a" / "note.txt", "hello")
    finally:
        os.umask(umask)
    assert path.read_text() == "hello"
    assert path.stat().st_mode & 0o777 == 0o644


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = atomic_write_text(tmp_path / "f.json", "old")

    def broken(tmp):
        with open(tmp, "w") as handle:
            handle.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, broken)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


def test_file_sha256_matches_hashlib(tmp_path):
    import hashlib

    path = atomic_write_text(tmp_path / "x.bin", "abc" * 1000)
    assert file_sha256(path) == hashlib.sha256(("abc" * 1000).encode()).hexdigest()
