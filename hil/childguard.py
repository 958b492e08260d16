"""Run a Python module as a child that ends when its parent does: ``python -m hil.childguard
MODULE ARGS...``.

A helper server started by a ``hil`` command (Prefect's temporary API server) runs in its own
session, so a Ctrl-C in the terminal does not stop it before the command has reported to it. If
the command itself is killed (SIGKILL, OOM), nothing would ever stop such a server; this guard
does: it runs ``MODULE`` as ``__main__`` in this process and watches the parent process id. Once
the parent is gone (the child has been re-parented), it sends itself SIGTERM, and ends the process
a few seconds later if the module does not stop on it.
"""

from __future__ import annotations

import os
import runpy
import signal
import sys
import threading
import time

POLL_S = 0.5
GRACE_S = 5.0


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os._exit(1)


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit("usage: python -m hil.childguard MODULE [ARGS...]")
    threading.Thread(target=_watch, args=(os.getppid(),), name="childguard", daemon=True).start()
    module, sys.argv = sys.argv[1], sys.argv[1:]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
