"""The networks: ActNet (conv + LSTM + dense) and AllForOne (one small net shared by all bones).

Both map a window of feature rows ``(batch, seq, F)`` (scaled) to the labels of the window's
last row ``(batch, L)`` with ``L = 6 · bones``.

- :class:`ActNet`: optional temporal convolutions over the time axis (length kept, optional
  max pooling), optional stacked LSTMs (sequences kept between layers; the last step's output
  goes on), dense layers, a linear output layer. Without LSTMs the (convolved) window is
  flattened into the dense layers (a dense-only net for ``seq = 1``).
- :class:`AllForOne`: the window is reshaped so each bone's own features map to its own 6
  outputs, the bones of a sample forming one batch of ``batch · bones`` (one call, never one
  per bone); optionally a one-hot bone identity is appended to each bone's inputs so the
  shared net can still learn what is bone-specific.

Regularisation as in the thesis's Keras models: kernel L1 / L2 / L1L2 on dense layers and an
L2 activity penalty on dense outputs, both times ``reg_scale``; see :meth:`regularization`.
"""

from __future__ import annotations

import torch
from torch import nn

from .architecture import REGULARIZERS, ModelConfig

__all__ = ["ACTIVATIONS", "REGULARIZERS", "ModelConfig", "build_model", "count_parameters"]

ACTIVATIONS = {"relu": nn.ReLU, "sigmoid": nn.Sigmoid, "tanh": nn.Tanh}


class _Core(nn.Module):
    """conv* -> lstm* -> dense* -> linear, on ``(batch, seq, inputs)``."""

    def __init__(self, cfg: ModelConfig, inputs: int, outputs: int) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        channels = inputs
        for units in cfg.cnn_units:
            self.convs.append(nn.Conv1d(channels, units, cfg.cnn_kernel, padding="same"))
            channels = units
        self.pool = nn.MaxPool1d(2, stride=1) if cfg.pooling and cfg.cnn_units else None
        self.lstms = nn.ModuleList()
        for units in cfg.rnn_units:
            self.lstms.append(nn.LSTM(channels, units, batch_first=True))
            channels = units
        width = channels if cfg.rnn_units else channels * cfg.seq_length
        self.dense = nn.ModuleList()
        self.norms = nn.ModuleList()
        for units in cfg.dnn_units:
            self.dense.append(nn.Linear(width, units))
            self.norms.append(nn.BatchNorm1d(units) if cfg.batch_norm else nn.Identity())
            width = units
        self.act = ACTIVATIONS[cfg.activation]()
        self.drop = nn.Dropout(cfg.dropout) if cfg.dropout > 0 else nn.Identity()
        self.out = nn.Linear(width, outputs)
        self.activations: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.convs:
            h = x.transpose(1, 2)  # (batch, channels, seq)
            for conv in self.convs:
                h = torch.relu(conv(h))
                if self.pool is not None:
                    h = self.pool(nn.functional.pad(h, (1, 0), mode="replicate"))
            x = h.transpose(1, 2)
        if self.lstms:
            for lstm in self.lstms:
                x, _ = lstm(x)
            x = x[:, -1]
        else:
            x = x.reshape(x.shape[0], -1)
        self.activations = []
        for dense, norm in zip(self.dense, self.norms):
            x = self.drop(self.act(norm(dense(x))))
            self.activations.append(x)
        return self.out(x)


class ActNet(nn.Module):
    """One network for all bones: ``(batch, seq, F) -> (batch, 6·bones)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.core = _Core(cfg, cfg.num_features, cfg.num_outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.core(x)


class AllForOne(nn.Module):
    """One small network shared by all bones; bones are folded into the batch."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        inputs = cfg.per_bone + (cfg.num_bones if cfg.bone_identity else 0)
        self.core = _Core(cfg, inputs, 6)
        self.register_buffer("identity", torch.eye(cfg.num_bones), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, s = x.shape[0], x.shape[1]
        nb, per = self.cfg.num_bones, self.cfg.per_bone
        h = x.reshape(b, s, nb, per).permute(0, 2, 1, 3)  # (batch, bones, seq, per_bone)
        if self.cfg.bone_identity:
            ident = self.identity.reshape(1, nb, 1, nb).expand(b, nb, s, nb)
            h = torch.cat([h, ident], dim=-1)
        h = h.reshape(b * nb, s, h.shape[-1])
        return self.core(h).reshape(b, nb * 6)


def build_model(cfg: ModelConfig) -> nn.Module:
    """The network ``cfg`` describes."""
    return ActNet(cfg) if cfg.kind == "actnet" else AllForOne(cfg)


def regularization(model: nn.Module) -> torch.Tensor:
    """Kernel and activity penalties of the last forward pass, times ``reg_scale`` (Keras
    semantics: sum of |w| / w² over dense kernels; mean over the batch of the summed squared
    dense activations)."""
    cfg: ModelConfig = model.cfg
    core: _Core = model.core
    total = torch.zeros((), device=core.out.weight.device)
    if cfg.reg_scale == 0:
        return total
    kernels = [d.weight for d in core.dense]
    if cfg.kernel_regularizer in ("l1", "l1l2"):
        total = total + sum(w.abs().sum() for w in kernels)
    if cfg.kernel_regularizer in ("l2", "l1l2"):
        total = total + sum((w * w).sum() for w in kernels)
    if cfg.activity_regularizer == "l2":
        total = total + sum((a * a).sum() / a.shape[0] for a in core.activations)
    return cfg.reg_scale * total


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
