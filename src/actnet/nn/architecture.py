"""A network's architecture as data (:class:`ModelConfig`): what a model bundle states and
what :func:`actnet.nn.models.build_model` builds. No PyTorch here, so a bundle's metadata
can be read where only ONNX Runtime is installed."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

#: Dense activations by name (the modules are in :mod:`actnet.nn.models`).
ACTIVATION_NAMES = ("relu", "sigmoid", "tanh")
REGULARIZERS = ("none", "l1", "l2", "l1l2")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a network (all sizes are lists, one entry per layer).

    Attributes:
        kind: ``"actnet"`` or ``"allforone"``.
        num_bones: bones in the data (6 outputs each).
        per_bone: feature values per bone (6, or 12 with velocities).
        seq_length: rows per input window.
        cnn_units, cnn_kernel, pooling: temporal convolutions (channels, kernel size, max-pool
            of width 2 / stride 1 after each, length kept).
        rnn_units: LSTM layer sizes.
        dnn_units: dense layer sizes.
        activation: dense activation, relu / sigmoid / tanh.
        dropout: dropout rate after each dense layer.
        batch_norm: batch normalisation between dense layers.
        kernel_regularizer: none / l1 / l2 / l1l2 on dense kernels.
        activity_regularizer: none / l2 on dense outputs.
        reg_scale: factor of both penalties.
        bone_identity: AllForOne only: append a one-hot bone id to each bone's inputs.
    """

    kind: str = "actnet"
    num_bones: int = 16
    per_bone: int = 6
    seq_length: int = 1
    cnn_units: tuple[int, ...] = ()
    cnn_kernel: int = 3
    pooling: bool = False
    rnn_units: tuple[int, ...] = ()
    dnn_units: tuple[int, ...] = (256,)
    activation: str = "relu"
    dropout: float = 0.0
    batch_norm: bool = False
    kernel_regularizer: str = "none"
    activity_regularizer: str = "none"
    reg_scale: float = 0.0
    bone_identity: bool = False

    def __post_init__(self) -> None:
        for name in ("cnn_units", "rnn_units", "dnn_units"):
            object.__setattr__(self, name, tuple(int(u) for u in getattr(self, name)))
        if self.kind not in ("actnet", "allforone"):
            raise ValueError(f"model kind must be 'actnet' or 'allforone', got {self.kind!r}")
        if self.activation not in ACTIVATION_NAMES:
            raise ValueError(f"activation must be one of {sorted(ACTIVATION_NAMES)}, got {self.activation!r}")
        if self.kernel_regularizer not in REGULARIZERS or self.activity_regularizer not in ("none", "l2"):
            raise ValueError(f"kernel_regularizer in {REGULARIZERS}, activity_regularizer in ('none', 'l2')")
        if self.seq_length < 1 or self.num_bones < 1 or self.per_bone < 1:
            raise ValueError("seq_length, num_bones and per_bone must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.cnn_units and self.cnn_kernel < 1:
            raise ValueError("cnn_kernel must be >= 1")

    @property
    def num_features(self) -> int:
        return self.num_bones * self.per_bone

    @property
    def num_outputs(self) -> int:
        return self.num_bones * 6

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("cnn_units", "rnn_units", "dnn_units"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model options {sorted(unknown)}")
        return cls(**d)
