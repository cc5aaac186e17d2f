"""The ``actnet`` command line: one sub-command per stage, one module per command group
(:mod:`.main` holds the app and registers the others)."""

from .main import app
from .simulate import unique_names

__all__ = ["app", "unique_names"]
