"""Atomic writes: a reader globbing for final names never sees a partial file."""

from __future__ import annotations

import pytest

from ddbench.io import atomic_path, write_text


def test_temp_name_is_hidden_and_never_matches_final_extension(tmp_path):
    target = tmp_path / "flight.parquet"
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        assert tmp.parent == tmp_path and tmp.name.startswith(".")
        assert list(tmp_path.glob("*.parquet")) == []  # not visible to readers while being written
    assert target.read_bytes() == b"half" and sorted(tmp_path.iterdir()) == [target]


def test_failed_write_keeps_previous_file_and_leaves_no_temp(tmp_path):
    target = write_text(tmp_path / "table.csv", "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("new, half")
            raise RuntimeError("writer died")
    assert target.read_text() == "old\n" and sorted(tmp_path.iterdir()) == [target]


def test_written_files_get_the_umask_mode_not_the_temporary_0600(tmp_path):
    """Results written atomically must be readable by others as a plain open() would make them."""
    import os
    import stat

    umask = os.umask(0o022)
    try:
        p = write_text(tmp_path / "t.md", "x")
    finally:
        os.umask(umask)
    from ddbench.io import _UMASK

    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~_UMASK
