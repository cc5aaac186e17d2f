"""What every ``actnet`` sub-command shares: the consoles and how bad input is reported."""

from __future__ import annotations

import sys
from typing import NoReturn

import typer
from rich.console import Console

#: Messages and progress go to stderr.
console = Console(stderr=True, soft_wrap=True)
#: Results go to stdout; tables keep every digit when stdout is a file or a pipe (rich would
#: fall back to 80 columns).
out = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 200)

#: Errors caused by the user's input or files (actnet's own errors are ValueError subclasses):
#: reported as one line, exit status 2, no traceback.
USER_ERRORS = (ValueError, OSError)


def fail(exc: BaseException, code: int = 2) -> NoReturn:
    console.print(f"[red]error:[/red] {exc}")
    raise typer.Exit(code) from None
