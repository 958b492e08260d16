"""Atomic writes: readers see the old file or the new one, and a failed write loses nothing."""

from __future__ import annotations

import os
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


def test_staged_dir_replaces_a_directory_whole_or_not_at_all(tmp_path: Path) -> None:
    from hil.io import staged_dir

    out = tmp_path / "model"
    with staged_dir(out) as tmp:
        (tmp / "a").write_text("1")
        (tmp / "b").write_text("1")
    with pytest.raises(KeyboardInterrupt), staged_dir(out) as tmp:  # interrupted half way
        (tmp / "a").write_text("2")
        raise KeyboardInterrupt
    assert {p.name: p.read_text() for p in out.iterdir()} == {"a": "1", "b": "1"}
    with staged_dir(out) as tmp:
        (tmp / "c").write_text("3")
    assert [p.name for p in out.iterdir()] == ["c"]  # the new directory, not a merge
    assert [p.name for p in tmp_path.iterdir()] == ["model"]  # no temporaries left


def test_temporaries_of_a_killed_process_are_removed_by_the_next_write(tmp_path: Path) -> None:
    import subprocess
    import sys

    from hil.io import atomic_write_text, staged_dir

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    pid = int(dead.stdout)  # a process id that no longer runs
    (tmp_path / f".model.tmp-{pid}-abcd1234").mkdir()
    (tmp_path / f".m.json.tmp-{pid}-abcd1234").write_text("half")
    (tmp_path / f".model.tmp-{os.getpid()}-live0000").mkdir()  # this process's own: kept
    with staged_dir(tmp_path / "model") as tmp:
        (tmp / "x").write_text("x")
    atomic_write_text(tmp_path / "m.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["model", "m.json", f".model.tmp-{os.getpid()}-live0000"]
    )
