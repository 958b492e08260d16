"""Long work shows its progress: a bar on a terminal (the command's own process), plain log lines
when stderr is not a terminal, nothing per epoch in a log."""

from __future__ import annotations

import fcntl
import logging
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from hil import progress
from hil.progress import Progress
from hil.task import ORIGINAL_LOCATION

BIN = Path(sys.executable).parent


def test_without_a_terminal_progress_is_a_log_line_per_tenth(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("HIL_PROGRESS", raising=False)
    assert progress.mode() == "lines"  # pytest's process is not the hil command's, nor a terminal
    with (
        caplog.at_level(logging.INFO, logger="hil.progress"),
        Progress(25, "execute D3 at new", "trial") as bar,
    ):
        for k in range(25):
            bar.advance(note=f"{k + 1} succeeded")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 10 and lines[-1] == "execute D3 at new: 25/25 trial (25 succeeded)"
    caplog.clear()
    with (
        caplog.at_level(logging.INFO, logger="hil.progress"),
        Progress(500, "fit x", "epoch", lines=False) as bar,
    ):
        for _ in range(500):
            bar.advance()
    assert not caplog.records  # epochs are never logged line by line


def test_a_bar_only_in_the_commands_own_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HIL_PROGRESS", raising=False)
    monkeypatch.setattr(progress, "_OWNER_PID", os.getpid() + 1)  # as in a worker process
    assert not progress.interactive()
    monkeypatch.setenv("HIL_PROGRESS", "off")
    assert Progress(3, "x").how == "off"


def _read_all(fd: int, proc: subprocess.Popen[bytes], timeout: float) -> bytes:
    out, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline:  # bounded
        ready, _, _ = select.select([fd], [], [], 0.5)
        if ready:
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
        elif proc.poll() is not None:
            break
    return out


@pytest.mark.slow
def test_hil_execute_draws_a_bar_on_a_terminal_and_logs_lines_otherwise(tmp_path: Path) -> None:
    args = [str(BIN / "hil"), "execute", "--replay", "sim", "--trials", "3"]
    args += ["--location", *map(str, ORIGINAL_LOCATION), "--set", "runtime.workers=1"]
    env = {**os.environ, "HIL_ROOT": str(tmp_path), "PREFECT_HOME": str(tmp_path / "prefect")}
    env.pop("HIL_PROGRESS", None)
    # On a terminal: tqdm's bar (carriage returns, the count) on stderr.
    main, sub = pty.openpty()
    fcntl.ioctl(sub, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a 120-column terminal
    proc = subprocess.Popen(
        [*args, "--out", str(tmp_path / "tty")], stdout=subprocess.DEVNULL, stderr=sub, env=env, cwd=tmp_path
    )
    os.close(sub)
    text = _read_all(main, proc, 300).decode(errors="replace")
    os.close(main)
    assert proc.wait(timeout=60) == 0, text[-2000:]
    assert "execute:" in text and "3/3" in text and "\r" in text, text[-2000:]
    assert "trial" in text and "succeeded" in text
    # Not a terminal: log lines, no bar.
    piped = subprocess.run(
        [*args, "--out", str(tmp_path / "pipe")], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert piped.returncode == 0, piped.stderr[-2000:]
    assert "execute: 3/3 trial (" in piped.stderr + piped.stdout
    assert "\r" not in piped.stderr
