"""Atomic writes: readers see the old file or the new one, and a failed write loses nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.io import atomic_write_text


def test_atomic_write_replaces_and_a_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "metrics.json"
    atomic_write_text(target, "old")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"

    with pytest.raises(TypeError):  # the temporary is opened, then the write fails
        atomic_write_text(target, 123)  # type: ignore[arg-type]
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no temporary left behind
