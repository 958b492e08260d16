"""The ``hil`` command line: one typer app; each command group lives in its own module here.

Heavy libraries (torch, pybullet, pinocchio, Prefect, MLflow) are imported inside the commands, so
``hil --help`` and light commands stay fast.
"""

from __future__ import annotations

import importlib

import typer

from hil.cli._common import setup_environment

app = typer.Typer(
    name="hil",
    help="Teach construction robots by demonstration: simulate, ingest, learn, execute, evaluate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Each module exposes ``register(app)``; the order is the order of ``hil --help``.
_COMMAND_MODULES = ["demo", "ingest", "lake", "calibrate", "assemble", "train", "execute", "pipeline"]

for _name in _COMMAND_MODULES:
    try:
        _mod = importlib.import_module(f"hil.cli.{_name}")
    except ModuleNotFoundError as _e:  # a command group not built yet
        if _e.name != f"hil.cli.{_name}":
            raise
        continue
    _mod.register(app)


def main() -> None:
    setup_environment()
    app()
