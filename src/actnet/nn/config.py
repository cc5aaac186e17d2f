"""Training configuration (TOML): fixed options and a search space of lists.

```toml
[data]                     # how the dataset is split (by clip, seeded)
split = "clip"             # or "contiguous" (the thesis's first 80 % / 10 % / 10 % of rows)
fractions = [0.8, 0.1, 0.1]
seed = 0

[fixed]                    # one value each
model = "actnet"           # or "allforone"
iterations = 2000
eval_every = 200           # full test-split evaluation period, iterations

[search]                   # lists: every combination is one trial
learning_rate = [1e-3, 1e-4]
batch_size = [512]
seq_length = [5]
rnn_units = [[512]]
dnn_units = [[2048]]
```

Any option may stand in ``[fixed]`` or, as a list of values, in ``[search]``. The options and
their defaults are :data:`DEFAULTS`. Two top-level keys (before any section): ``threads = N``
sets PyTorch's CPU threads (0: its default) and ``tensorboard = true`` writes event files.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..data.scaling import KINDS as SCALER_KINDS

#: Every trial option with its default.
DEFAULTS: dict[str, object] = {
    # model
    "model": "actnet",
    "cnn_units": [],
    "cnn_kernel": 3,
    "pooling": False,
    "rnn_units": [],
    "dnn_units": [256, 256],
    "activation": "relu",
    "dropout": 0.0,
    "batch_norm": False,
    "kernel_regularizer": "none",
    "activity_regularizer": "none",
    "reg_scale": 0.0,
    "bone_identity": False,
    # optimisation
    "learning_rate": 1e-3,
    "batch_size": 256,
    "seq_length": 1,
    "iterations": 1000,
    "loss": "l2",
    "eval_every": 100,
    "early_stopping": 0,
    "thesis_window": False,
    "seed": 0,
    # scaling
    "x_scaler": "standard",
    "y_scaler": "standard",
    "minmax_range": [-1.0, 1.0],
}

DATA_DEFAULTS: dict[str, object] = {"split": "clip", "fractions": [0.8, 0.1, 0.1], "seed": 0}


@dataclass
class TrainConfig:
    """Fixed options, search space and data settings of a training run."""

    fixed: dict = field(default_factory=dict)
    search: dict = field(default_factory=dict)
    data: dict = field(default_factory=lambda: dict(DATA_DEFAULTS))
    tensorboard: bool = False
    threads: int = 0
    source: str = "<config>"

    def __post_init__(self) -> None:
        unknown = (set(self.fixed) | set(self.search)) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"{self.source}: unknown options {sorted(unknown)}; known: {sorted(DEFAULTS)}")
        both = set(self.fixed) & set(self.search)
        if both:
            raise ValueError(f"{self.source}: options {sorted(both)} are both fixed and searched")
        for key, values in self.search.items():
            if not isinstance(values, list) or not values:
                raise ValueError(f"{self.source}: search option {key!r} must be a non-empty list of values")
        unknown_data = set(self.data) - set(DATA_DEFAULTS)
        if unknown_data:
            raise ValueError(f"{self.source}: unknown [data] options {sorted(unknown_data)}")
        self.data = {**DATA_DEFAULTS, **self.data}
        self._check_data()

    def _check_data(self) -> None:
        """``[data]``: split a known name, fractions three finite numbers >= 0 adding up to 1
        with some rows to train on, seed an integer >= 0."""
        d, where = self.data, f"{self.source}: [data]"
        if d["split"] not in ("clip", "contiguous"):
            raise ValueError(f"{where} split must be 'clip' or 'contiguous', got {d['split']!r}")
        f = d["fractions"]
        numbers = isinstance(f, list) and len(f) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0 for x in f)
        if not numbers or abs(sum(f) - 1.0) > 1e-6 or not f[0] > 0:
            raise ValueError(f"{where} fractions must be three numbers >= 0 (train, validation, test) adding up to 1, train > 0; got {f!r}")
        if not isinstance(d["seed"], int) or isinstance(d["seed"], bool) or d["seed"] < 0:
            raise ValueError(f"{where} seed must be an integer >= 0, got {d['seed']!r}")

    def validate(self) -> None:
        """Check every trial's options (types and ranges) before anything runs."""
        for i, t in enumerate(self.trials()):
            where = f"{self.source}: trial {i}"
            for key in ("iterations", "batch_size", "seq_length", "eval_every"):
                if not isinstance(t[key], int) or isinstance(t[key], bool) or t[key] < 1:
                    raise ValueError(f"{where}: {key} must be an integer >= 1, got {t[key]!r}")
            if not isinstance(t["early_stopping"], int) or t["early_stopping"] < 0:
                raise ValueError(f"{where}: early_stopping must be an integer >= 0, got {t['early_stopping']!r}")
            if not isinstance(t["learning_rate"], (int, float)) or not t["learning_rate"] > 0:
                raise ValueError(f"{where}: learning_rate must be a positive number, got {t['learning_rate']!r}")
            for key, allowed in (("model", ("actnet", "allforone")), ("loss", ("l1", "l2")), ("x_scaler", SCALER_KINDS), ("y_scaler", SCALER_KINDS)):
                if t[key] not in allowed:
                    raise ValueError(f"{where}: {key} must be one of {list(allowed)}, got {t[key]!r}")
            for key in ("cnn_units", "rnn_units", "dnn_units"):
                if not isinstance(t[key], list) or not all(isinstance(u, int) and u > 0 for u in t[key]):
                    raise ValueError(f"{where}: {key} must be a list of positive integers, got {t[key]!r}")
            for key, default in DEFAULTS.items():
                if not _same_kind(t[key], default):
                    raise ValueError(f"{where}: {key} must be {_KIND_NAMES[_kind(default)]} (like its default {default!r}), got {t[key]!r}")

    def trials(self) -> list[dict]:
        """Every combination of the search space over the fixed options, in a stable order."""
        keys = list(self.search)
        base = {**DEFAULTS, **self.fixed}
        return [{**base, **dict(zip(keys, combo))} for combo in itertools.product(*(self.search[k] for k in keys))]

    def to_dict(self) -> dict:
        return {"fixed": self.fixed, "search": self.search, "data": self.data, "tensorboard": self.tensorboard, "threads": self.threads}


def _kind(value: object) -> type:
    return bool if isinstance(value, bool) else float if isinstance(value, (int, float)) and not isinstance(value, int) else type(value)


_KIND_NAMES = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string", list: "a list of finite numbers"}


def _same_kind(value: object, default: object) -> bool:
    """Whether ``value`` has the type of ``default`` (an int passes for a float; a bool for
    neither; NaN and infinities for nothing), lists element by element."""
    want, got = _kind(default), _kind(value)
    if isinstance(value, float) and not math.isfinite(value):
        return False
    if isinstance(value, list) and any(isinstance(v, float) and not math.isfinite(v) for v in value):
        return False
    return got is want or (want is float and got is int)


def load_config(path: str | Path) -> TrainConfig:
    """Read a TOML training config; errors name the file and the option."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training config not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: {exc}") from None
    unknown = set(raw) - {"fixed", "search", "data", "tensorboard", "threads"}
    if unknown:
        raise ValueError(f"{path}: unknown sections {sorted(unknown)}; expected [fixed], [search], [data], tensorboard, threads")
    for section in ("fixed", "search", "data"):
        if not isinstance(raw.get(section, {}), dict):
            raise ValueError(f"{path}: {section} must be a section ([{section}] with options under it), got {raw[section]!r}")
    if not raw.get("fixed") and not raw.get("search"):
        raise ValueError(f"{path}: no training options: name at least one under [fixed] or [search] (configs/demo.toml is an example); an empty config would silently train every default")
    threads, tensorboard = raw.get("threads", 0), raw.get("tensorboard", False)
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 0:
        raise ValueError(f"{path}: threads must be an integer >= 0 (0: PyTorch's default), got {threads!r}")
    if not isinstance(tensorboard, bool):
        raise ValueError(f"{path}: tensorboard must be true or false, got {tensorboard!r}")
    config = TrainConfig(
        fixed=raw.get("fixed", {}), search=raw.get("search", {}), data=raw.get("data", {}),
        tensorboard=tensorboard, threads=threads, source=str(path),
    )  # fmt: skip
    config.validate()
    return config


def trial_summary(params: dict) -> str:
    """The thesis's description of a trial: ``lr=…, batchsize=…, seq_length=…, dnn=[…], rnn=[…]``."""
    return (
        f"lr={params['learning_rate']}, batchsize={params['batch_size']}, seq_length={params['seq_length']}, "
        f"dnn={list(params['dnn_units'])}, rnn={list(params['rnn_units'])}"
        + (f", cnn={list(params['cnn_units'])}" if params["cnn_units"] else "")
    )
