"""Progress of long work: a bar on a terminal, plain log lines elsewhere.

:class:`Progress` counts finished units (training fits, epochs, execution trials). It draws a tqdm
bar on stderr when the work runs in the ``hil`` command's own process, stderr is a terminal and no
Prefect worker runs the flow (:func:`interactive`); otherwise it logs one line per tenth of the
work (through the Prefect run logger inside a flow or task, where the Prefect UI shows it), or
nothing with ``lines=False`` (per-epoch counts would drown a log). ``HIL_PROGRESS=bar|lines|off``
overrides the choice. Work running in worker processes (the local pool, Dask) draws no bars: the
command's process counts what they finish.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

log = logging.getLogger("hil.progress")
_OWNER_PID: int | None = None  # the `hil` command's process (set by hil.cli.main)


def claim_terminal() -> None:
    """Mark this process as the one whose terminal bars may be drawn on (the ``hil`` command)."""
    global _OWNER_PID
    _OWNER_PID = os.getpid()


def mode() -> str:
    """``bar``, ``lines`` or ``off``: ``$HIL_PROGRESS`` if set, else ``bar`` in the command's own
    process on a terminal outside a Prefect worker's flow run, else ``lines``."""
    forced = os.environ.get("HIL_PROGRESS", "").strip().lower()
    if forced in ("bar", "lines", "off"):
        return forced
    return "bar" if interactive() else "lines"


def interactive() -> bool:
    """True where a bar can be drawn: the ``hil`` command's process, stderr a terminal, and the flow
    not run by a Prefect worker (which sets ``PREFECT__FLOW_RUN_ID``)."""
    if os.getpid() != _OWNER_PID or os.environ.get("PREFECT__FLOW_RUN_ID"):
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _logger() -> Any:
    try:
        from prefect.exceptions import MissingContextError
        from prefect.logging import get_run_logger

        try:
            return get_run_logger()
        except MissingContextError:
            return log
    except ImportError:  # pragma: no cover - prefect is a dependency
        return log


class Progress:
    """``total`` units of work named ``desc``; :meth:`advance` as they finish. A context manager."""

    def __init__(self, total: int, desc: str, unit: str = "it", lines: bool = True) -> None:
        self.total, self.desc, self.unit, self.done = int(total), desc, unit, 0
        how = mode()
        if how == "lines" and not lines:
            how = "off"
        self.how = how if self.total > 0 else "off"
        self._bar: Any = None
        self._next_line = 1
        if self.how == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)

    def advance(self, n: int = 1, note: str = "") -> None:
        """``n`` more units finished; ``note`` (e.g. ``"12 ok"``) is shown beside the count."""
        self.done += n
        if self._bar is not None:
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            self._bar.update(n)
        elif self.how == "lines":
            tenth = 10 * self.done // self.total
            if tenth >= self._next_line or self.done >= self.total:
                self._next_line = tenth + 1
                extra = f" ({note})" if note else ""
                _logger().info("%s: %d/%d %s%s", self.desc, self.done, self.total, self.unit, extra)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
