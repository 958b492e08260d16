"""The docs cannot drift from the code they describe."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CLI_DOC = ["hil.cli", "utils", "docs", "--name", "hil", "--title", "hil: the command-line reference"]


def test_the_cli_reference_is_the_cli_itself(tmp_path: Path) -> None:
    """docs/cli.md is generated from the typer app (`make docs`); regenerating it changes nothing."""
    out = tmp_path / "cli.md"
    subprocess.run(
        [str(BIN / "typer"), *CLI_DOC, "--output", str(out)], check=True, capture_output=True, cwd=PROJECT
    )
    assert (PROJECT / "docs" / "cli.md").read_text() == out.read_text(), (
        "docs/cli.md is stale: run `make docs`"
    )


def test_the_readme_stays_short_and_links_only_to_docs_that_exist() -> None:
    import re

    readme = (PROJECT / "README.md").read_text()
    assert len(readme.splitlines()) <= 120
    for link in re.findall(r"\]\((docs/[^)]+)\)", readme):
        assert (PROJECT / link).is_file(), link
