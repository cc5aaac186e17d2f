"""What every ``actnet`` sub-command shares: the consoles and how bad input is reported."""

from __future__ import annotations

import sys
from typing import Annotated, NoReturn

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


#: ``--servo-stiffness``, shared by the commands that build a scene.
ServoStiffness = Annotated[
    float,
    typer.Option(
        min=0.0,
        help="How hard follower bones resist pushes within a step (a box, a collision), in multiples of the deadbeat gain: "
        "implicit damping k*M/dt with the matching force, so without contact the commanded velocity is still reached exactly. "
        "0: the thesis's explicit forces.",
    ),
]


def fail(exc: BaseException, code: int = 2) -> NoReturn:
    console.print(f"[red]error:[/red] {exc}")
    raise typer.Exit(code) from None
