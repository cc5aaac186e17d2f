"""``python -m actnet.cli``."""

from .main import app

app()
