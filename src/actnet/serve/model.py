"""What a server serves: a free-body bundle or a jointed-body policy bundle, behind one face.

:class:`~actnet.serve.server.InferenceServer` and :class:`~actnet.ubii.bridge.UbiiBridge` keep
one input window per session, batch the windows and answer each with a row of the model's
output. The two bundle kinds differ in what a row is, so each gets an adapter:

- :class:`FreeBodyModel` (``format: "actnet-bundle"``, :mod:`actnet.nn.bundle`): a STATE holds
  one step's feature row ``(F,)``, the window the last ``seq_length`` rows, the answer the
  velocities ``(6·bones,)`` (m/s, rad/s); sessions may speak Unity's frame. Protocol 1 and 2.
- :class:`PolicyModel` (``format: "actnet-policy"``, :mod:`actnet.nn.policy_bundle`): a STATE
  holds the jointed body's raw observation ``(O,)``, the window is that one row, the answer
  the action ``(A,)`` in [-1, 1]; actnet's frame only. Protocol 2 only: its HELLO and WELCOME
  declare the body and the layouts, which a client must check before it drives a body.

:meth:`ServedModel.layouts` is what protocol 2's WELCOME declares: ``body``, ``observation``
and ``action`` (name, dtype, shape of one row, column names, units).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..nn.bundle import META_FILE, Bundle, BundleError, OnnxRunner, load_bundle
from ..nn.policy_bundle import FORMAT as POLICY_FORMAT
from ..nn.policy_bundle import PolicyBundle, PolicyRunner, load_policy_bundle
from .convert import FRAMES, FrameConverter


class ServedModel:
    """The face both kinds show a server (see the module docstring).

    Attributes:
        bundle: the loaded bundle; ``name`` its directory's name; ``sha256`` its ONNX file's.
        body_kind: ``"free"`` or ``"jointed"``.
        dt: control step, s. seq_length: rows per window. num_inputs: values per STATE.
        num_outputs: values per answer. protocols: protocol versions it can be served in.
        frames: session frames it can be served in.
    """

    bundle: Bundle | PolicyBundle
    body_kind: str
    seq_length: int
    num_inputs: int
    num_outputs: int
    protocols: tuple[int, ...]
    frames: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.bundle.path.name

    @property
    def sha256(self) -> str:
        return self.bundle.meta["sha256"]["onnx"]

    @property
    def dt(self) -> float:
        return self.bundle.dt

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """Answers ``(batch, num_outputs)`` float32 for checked (finite) windows
        ``(batch, seq_length, num_inputs)`` float32 in actnet's frame."""
        raise NotImplementedError

    def converter(self, frame: str) -> FrameConverter:
        """The converter of a session in ``frame`` (one of :attr:`frames`)."""
        raise NotImplementedError

    def features_match(self, features: str | dict) -> bool:
        """Whether a HELLO's ``features`` (a set name or a partial spec) is what this reads."""
        raise NotImplementedError

    def welcome_fields(self) -> dict:
        """WELCOME's bundle-specific fields: ``bundle``, ``features``, ``bones``, ``seq_length``,
        ``num_features``, ``num_outputs``."""
        raise NotImplementedError

    def layouts(self) -> dict:
        """``{"body", "observation", "action"}``: what protocol 2's WELCOME declares."""
        raise NotImplementedError


class FreeBodyModel(ServedModel):
    """A free-body bundle: features in, per-bone velocities out."""

    body_kind = "free"
    protocols = (1, 2)
    frames = FRAMES

    def __init__(self, bundle: Bundle, threads: int = 1) -> None:
        self.bundle = bundle
        self.spec = bundle.spec
        self.runner = OnnxRunner(bundle, threads=threads)
        self.seq_length = bundle.seq_length
        self.num_inputs = self.spec.num_features
        self.num_outputs = bundle.num_outputs

    def predict(self, windows: np.ndarray) -> np.ndarray:
        return self.runner.predict(windows, False)

    def converter(self, frame: str) -> FrameConverter:
        return FrameConverter(self.spec, frame)

    def features_match(self, features: str | dict) -> bool:
        if isinstance(features, str):
            return features == self.spec.name
        mine = self.spec.to_dict()
        return all(mine.get(k) == v for k, v in features.items())

    def welcome_fields(self) -> dict:
        b = self.bundle
        return {
            "bundle": {"name": self.name, "sha256": self.sha256, "kind": b.config.kind, "params": b.meta.get("params")},
            "features": self.spec.to_dict(), "bones": list(self.spec.bones), "seq_length": self.seq_length,
            "num_features": self.num_inputs, "num_outputs": self.num_outputs,
        }  # fmt: skip

    def layouts(self) -> dict:
        spec = self.spec
        return {
            "body": {"kind": "free", "bones": list(spec.bones), "control_dt": self.dt},
            "observation": {"name": "features", "dtype": "float32", "shape": [self.num_inputs], "columns": spec.feature_columns(),
                            "set": spec.name, "seq_length": self.seq_length, "units": spec.units()},
            "action": {"name": "velocities", "dtype": "float32", "shape": [self.num_outputs], "columns": spec.label_columns(),
                       "kind": "velocity", "units": {"vel": "m/s", "angvel": "rad/s"}},
        }  # fmt: skip


class _Identity:
    """The converter of a session in actnet's own frame: rows pass unchanged."""

    frame = "world"
    identity = True

    @staticmethod
    def features_in(row: np.ndarray) -> np.ndarray:
        return row

    @staticmethod
    def velocities_out(y: np.ndarray) -> np.ndarray:
        return y


class PolicyModel(ServedModel):
    """A jointed-body policy bundle: the raw observation in, the action out."""

    body_kind = "jointed"
    protocols = (2,)
    frames = ("world",)
    seq_length = 1

    def __init__(self, bundle: PolicyBundle, threads: int = 1) -> None:
        self.bundle = bundle
        self.runner = PolicyRunner(bundle, threads=threads)
        self.num_inputs = bundle.num_observations
        self.num_outputs = bundle.num_actions

    def predict(self, windows: np.ndarray) -> np.ndarray:
        return self.runner.predict(windows[:, -1], check_finite=False)

    def converter(self, frame: str):
        if frame != "world":
            raise ValueError(f"a jointed policy is served in actnet's frame only, not {frame!r}")
        return _Identity()

    def features_match(self, features: str | dict) -> bool:
        return False  # it reads an observation, not a free-body feature set

    def welcome_fields(self) -> dict:
        m = self.bundle.meta
        bones = [m["body"]["root"], *m["body"]["joints"]]  # checked on load
        arch = m["architecture"] if isinstance(m["architecture"], dict) else {}
        return {
            "bundle": {"name": self.name, "sha256": self.sha256, "kind": arch.get("kind"), "format": POLICY_FORMAT},
            "features": None, "bones": bones, "seq_length": 1, "num_features": self.num_inputs, "num_outputs": self.num_outputs,
        }  # fmt: skip

    def layouts(self) -> dict:
        m = self.bundle.meta
        return {"body": dict(m["body"]), "observation": _one_row(m["observation"]), "action": _one_row(m["action"])}


def _one_row(io: dict) -> dict:
    """A bundle's layout ``io`` (shape ``["batch", n]``) as one STATE's or ACTION's (``[n]``)."""
    return {k: v for k, v in io.items() if k != "shape"} | {"shape": [int(io["shape"][1])]}


def bundle_format(path: str | Path) -> str | None:
    """The ``format`` field of the bundle directory ``path`` (None when unreadable: the
    loader then names what is wrong)."""
    try:
        meta = json.loads((Path(path) / META_FILE).read_text())
    except (OSError, ValueError):
        return None
    return meta.get("format") if isinstance(meta, dict) else None


def load_served_bundle(path: str | Path) -> Bundle | PolicyBundle:
    """A free-body bundle or a policy bundle, by its ``format``, read and verified."""
    if isinstance(path, (Bundle, PolicyBundle)):
        return path
    return load_policy_bundle(path, check_body=False) if bundle_format(path) == POLICY_FORMAT else load_bundle(path)


def served_model(bundle: ServedModel | Bundle | PolicyBundle | str | Path, threads: int = 1) -> ServedModel:
    """The :class:`ServedModel` of a bundle or bundle directory (either kind); a
    :class:`ServedModel` is returned as it is (its runner keeps its threads)."""
    if isinstance(bundle, ServedModel):
        return bundle
    bundle = load_served_bundle(bundle)
    if isinstance(bundle, PolicyBundle):
        return PolicyModel(bundle, threads)
    if isinstance(bundle, Bundle):
        return FreeBodyModel(bundle, threads)
    raise BundleError(f"not a bundle: {bundle!r}")
