"""``python -m actnet.cli``."""

from .main import app

if __name__ == "__main__":  # a worker process started by multiprocessing imports this module too
    app()
