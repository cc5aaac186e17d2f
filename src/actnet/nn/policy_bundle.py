"""Policy bundles: a jointed-body policy as a directory that other programs can run.

The free body's bundles (:mod:`actnet.nn.bundle`) map tracking errors to velocities; a policy
of the jointed body maps its observation to an action, and the bundle says for which body,
which observation and which action, so an engine needs nothing else::

    bundle.json           format "actnet-policy": the body (kind, joints and their DOFs, the
                          servo gains, control and physics steps), the observation's and the
                          action's layouts (names, shapes, units, column names), the
                          architecture, the observation normaliser, metrics, provenance, sha256s
    weights.safetensors   the network's ``state_dict`` (float32; no pickle)
    model.onnx            ONNX opset 15, standard ops only, normaliser folded in

``model.onnx`` takes ``observation (batch, O)`` float32, the raw observation of
``actnet/JointedTrack-v0`` (:mod:`actnet.data.proprio`, ``O = 151``; 55 more per entry of
``observation.lookahead``, the reference that many control steps on; with
``observation.previous_action`` true, 37 more: the action decided at the last control step
ends it), and returns
``action (batch, A)`` float32 in [-1, 1], the deterministic (mean) action, in units of
``action.scale_rad`` per joint DOF (``A = 37``, one per servo), of one of two kinds:

- ``action.kind = "pd"``: residual PD targets, the reference's pose one control step ahead
  turned by the action (:func:`actnet.sim.servo.residual_targets`; PPO's policies);
- ``action.kind = "servo"``: offsets added to the servos' targets on that pose
  (:func:`actnet.sim.servo.offset_targets`; the expert's plans, and the policies distilled
  from it).

Both are zero on the reference. The graph computes::

    action = clip(net(clip((observation - mean) * inv_std, -clip_obs, clip_obs)), -1, 1)

(``inv_std = 1 / sqrt(var + eps)`` of the running statistics PPO normalised with).

Writing (:mod:`actnet.nn.jointed_ppo`) is atomic: built and verified (ONNX Runtime against
PyTorch) in a temporary directory, then renamed into place. Reading checks every file against
its sha256 and the layouts against this actnet's body and observation; running one needs
numpy and ONNX Runtime (and MuJoCo, whose body definition the layouts are checked against).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bundle import BundleError, BundleFiles, check_files, onnx_session, read_meta

FORMAT = "actnet-policy"
SCHEMA_VERSION = 1
META_FILE = "bundle.json"
WEIGHTS_FILE = "weights.safetensors"
ONNX_FILE = "model.onnx"
INPUT_NAME = "observation"
OUTPUT_NAME = "action"
BATCH_DIM = "batch"
OPSET = 15
ACTION_KINDS = ("pd", "servo")  # see the module docstring

REQUIRED_FIELDS = (
    "schema_version", "format", "body", "observation", "action", "architecture", "normalizer",
    "metrics", "training", "actnet_version", "files", "sha256", "onnx_opset", "onnx_ops",
)  # fmt: skip


@dataclass
class PolicyBundle(BundleFiles):
    """A loaded, verified policy bundle (``path``, ``meta``: see :class:`BundleFiles`)."""

    @property
    def num_observations(self) -> int:
        return int(self.meta["observation"]["shape"][1])

    @property
    def num_actions(self) -> int:
        return int(self.meta["action"]["shape"][1])

    @property
    def action_scale_rad(self) -> float:
        return float(self.meta["action"]["scale_rad"])

    @property
    def action_kind(self) -> str:
        """``"pd"`` or ``"servo"`` (see the module docstring)."""
        return str(self.meta["action"]["kind"])

    @property
    def previous_action(self) -> bool:
        """Whether the observation ends with the action decided at the last control step."""
        return bool(self.meta["observation"].get("previous_action", False))

    @property
    def lookahead(self) -> tuple[int, ...]:
        """The control steps ahead whose reference frames the observation holds (``ahead<a>.*``)."""
        return tuple(self.meta["observation"].get("lookahead", ()))

    @property
    def latency_steps(self) -> int:
        """The control steps late the observations it was trained on were."""
        return int(self.meta["observation"].get("latency_steps", 0))

    @property
    def dt(self) -> float:
        return float(self.meta["body"]["control_dt"])

    @property
    def servo(self) -> dict:
        return dict(self.meta["body"]["servo"])

    @property
    def gains(self):
        """``body.servo`` as :class:`~actnet.sim.servo.ServoGains` (imports MuJoCo)."""
        from ..sim.servo import ServoGains

        return ServoGains(**self.servo)


def load_policy_bundle(path: str | Path, check_body: bool = True) -> PolicyBundle:
    """Read and validate the policy bundle directory ``path`` (files present, sha256s match,
    schema version, layouts well formed and, with ``check_body``, those of this actnet's
    jointed body and observation, which needs MuJoCo). Raises
    :class:`~actnet.nn.bundle.BundleError` naming the file and field.

    A server passes ``check_body=False``: it runs the network and declares the bundle's
    layouts to its clients (protocol 2), whose HELLO says which body and layouts they
    compute; so a serving machine needs neither MuJoCo nor this actnet's body."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"{path}: not a policy bundle directory (not found or not a directory)")
    meta_path = path / META_FILE
    meta = read_meta(meta_path, "an actnet policy bundle")

    def bad(fieldname: str, why: str) -> BundleError:
        return BundleError(f"{meta_path}: field '{fieldname}': {why}")

    if meta.get("format") != FORMAT:
        hint = " (a free-body bundle: it drives --body free)" if meta.get("format") == "actnet-bundle" else ""
        raise bad("format", f"expected {FORMAT!r}, got {meta.get('format')!r}{hint}")
    if meta.get("schema_version") != SCHEMA_VERSION or isinstance(meta.get("schema_version"), bool):
        raise bad("schema_version", f"version {meta.get('schema_version')!r} is not supported (this actnet reads {SCHEMA_VERSION})")
    missing = [k for k in REQUIRED_FIELDS if k not in meta]
    if missing:
        raise BundleError(f"{meta_path}: missing field(s) {', '.join(repr(m) for m in missing)}")
    previous, lookahead = _previous_action(meta, bad), _lookahead(meta, bad)
    _check_layouts(meta, bad, expected_layouts(previous, lookahead) if check_body else None, previous, lookahead)
    check_files(path, meta, bad)
    return PolicyBundle(path=path, meta=meta)


def expected_layouts(previous_action: bool = False, lookahead: tuple[int, ...] = ()) -> tuple[dict, list[str], list[str]]:
    """This actnet's jointed body and its layouts: (``body`` without servo and steps, the
    observation's column names, with ``lookahead`` holding the reference frames that many
    control steps ahead and with ``previous_action`` ending with the last action's, the
    action's column names)."""
    from ..data.proprio import JointedFeatureSpec, VERSION
    from ..sim.jointed_body import JOINTS
    from ..rig import BONES

    spec = JointedFeatureSpec(previous_action=previous_action, lookahead=lookahead)
    dofs = JointedFeatureSpec(labels="servo_action").label_columns()  # offset.<bone>.*, one per servo
    joints = {bone: JOINTS[bone].kind for bone in BONES[1:]}
    return {"kind": "jointed", "root": BONES[0], "joints": joints, "observation_set": f"{spec.name}/{VERSION}"}, spec.feature_columns(), dofs


def _previous_action(meta: dict, bad) -> bool:
    """``observation.previous_action`` of a bundle's metadata (absent: false)."""
    io = meta["observation"]
    value = io.get("previous_action", False) if isinstance(io, dict) else False
    if not isinstance(value, bool):
        raise bad("observation.previous_action", f"must be true or false, got {value!r}")
    return value


def _lookahead(meta: dict, bad) -> tuple[int, ...]:
    """``observation.lookahead`` of a bundle's metadata (absent: none)."""
    from ..data.proprio import check_lookahead

    try:
        return check_lookahead(meta["observation"].get("lookahead", ()) if isinstance(meta["observation"], dict) else ())
    except ValueError as exc:
        raise bad("observation.lookahead", str(exc)) from None


def _check_layouts(meta: dict, bad, expected: tuple[dict, list[str], list[str]] | None, previous_action: bool = False, lookahead: tuple[int, ...] = ()) -> None:
    """The body and the layouts: well formed (an observation ends with the previous action's
    columns exactly when ``previous_action``), and with ``expected`` (:func:`expected_layouts`)
    this actnet's."""
    got = meta["body"]
    if not isinstance(got, dict):
        raise bad("body", "must be an object")
    if got.get("kind") != "jointed":
        raise bad("body.kind", f"must be 'jointed', got {got.get('kind')!r}")
    if expected is None:
        if not isinstance(got.get("root"), str) or not isinstance(got.get("joints"), dict):
            raise bad("body", "must name its root (a bone) and its joints (an object: bone -> joint kind)")
        obs_columns, act_columns = _columns(meta, "observation", bad), _columns(meta, "action", bad)
        from ..data.proprio import previous_action_columns

        ends = len(obs_columns) > len(act_columns) and obs_columns[-len(act_columns) :] == previous_action_columns(act_columns)
        if ends != previous_action:
            raise bad("observation.previous_action", f"is {str(previous_action).lower()}, but the observation's columns {'end' if ends else 'do not end'} with prev.<column> of every action column")
        ahead = list(dict.fromkeys(int(c[5:].partition(".")[0]) for c in obs_columns if c.startswith("ahead") and c[5:].partition(".")[0].isdigit()))
        if ahead != list(lookahead):
            raise bad("observation.lookahead", f"is {list(lookahead)}, but the observation's columns look ahead {ahead} control steps (ahead<a>.*)")
    else:
        body, obs_columns, act_columns = expected
        for key, want in body.items():
            if got.get(key) != want:
                raise bad(f"body.{key}", f"{got.get(key)!r} is not this actnet's jointed body ({want!r})")
    for key in ("control_dt", "physics_dt"):
        if not _positive(got.get(key)):
            raise bad(f"body.{key}", f"must be a positive number of seconds, got {got.get(key)!r}")
    servo = got.get("servo")
    keys = ("stiffness_rad", "damping_s")
    if not isinstance(servo, dict) or sorted(servo) != sorted(keys) or not all(_positive(servo[k]) for k in keys):
        raise bad("body.servo", f"must hold positive numbers stiffness_rad and damping_s and nothing else, got {servo!r}")
    for key, name, columns in (("observation", INPUT_NAME, obs_columns), ("action", OUTPUT_NAME, act_columns)):
        io = meta[key]
        if not isinstance(io, dict):
            raise bad(key, "must be an object")
        if io.get("name") != name or io.get("dtype") != "float32":
            raise bad(key, f"expected name {name!r} and dtype 'float32', got {io.get('name')!r} and {io.get('dtype')!r}")
        if io.get("shape") != [BATCH_DIM, len(columns)]:
            hint = f" (observation.previous_action is {str(previous_action).lower()}, observation.lookahead {list(lookahead)})" if key == "observation" else ""
            raise bad(f"{key}.shape", f"{io.get('shape')} is not this actnet's layout {[BATCH_DIM, len(columns)]}{hint}")
        got_columns = io.get("columns")
        if got_columns != columns:
            at, theirs, mine = first_difference(got_columns if isinstance(got_columns, list) else [], columns)
            raise bad(f"{key}.columns", f"column {at} is {theirs!r}, this actnet's layout has {mine!r} there")
    action = meta["action"]
    if action.get("kind") not in ACTION_KINDS:
        raise bad("action.kind", f"one of {ACTION_KINDS}, got {action.get('kind')!r}")
    if not _positive(action.get("scale_rad")):
        raise bad("action.scale_rad", f"must be a positive number of radians, got {action.get('scale_rad')!r}")


def first_difference(theirs: list, ours: list) -> tuple[int, object, object]:
    """``(index, theirs[index], ours[index])`` at the first index where two column lists
    differ (``"(none)"`` past the end of one)."""
    at = next((i for i, (a, b) in enumerate(zip(theirs, ours)) if a != b), min(len(theirs), len(ours)))
    return at, (theirs[at] if at < len(theirs) else "(none)"), (ours[at] if at < len(ours) else "(none)")


def _columns(meta: dict, key: str, bad) -> list[str]:
    """The column names of layout ``key`` as the bundle states them (a non-empty list of
    strings, no name twice)."""
    io = meta[key]
    columns = io.get("columns") if isinstance(io, dict) else None
    if not isinstance(columns, list) or not columns or not all(isinstance(c, str) for c in columns) or len(set(columns)) != len(columns):
        raise bad(f"{key}.columns", "must be a non-empty list of distinct column names")
    return columns


def _positive(value) -> bool:
    """A finite positive JSON number (not a boolean)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


class PolicyRunner:
    """ONNX Runtime inference of a policy bundle (CPU): raw observations in, actions out.

    Args:
        bundle_or_path: a :class:`PolicyBundle` or its directory (loaded and verified).
        threads: ONNX Runtime intra-op threads (1: no thread pool, best for one small batch
            per control step).
    """

    def __init__(self, bundle_or_path: PolicyBundle | str | Path, threads: int = 1) -> None:
        self.bundle = bundle_or_path if isinstance(bundle_or_path, PolicyBundle) else load_policy_bundle(bundle_or_path)
        self.session = onnx_session(self.bundle.onnx_path, threads)
        self.num_observations, self.num_actions = self.bundle.num_observations, self.bundle.num_actions

    def predict(self, observation: np.ndarray, check_finite: bool = True) -> np.ndarray:
        """Actions ``(batch, A)`` float32 in [-1, 1] for raw observations ``(batch, O)``
        (``check_finite=False``: the caller has checked them, as the server does per STATE)."""
        x = np.ascontiguousarray(observation, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.num_observations or x.shape[0] < 1:
            raise ValueError(f"observation must have shape (batch, {self.num_observations}) with batch >= 1, got {x.shape}")
        if check_finite and not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0]
            raise ValueError(f"observation holds non-finite values (first at index {tuple(int(i) for i in bad)})")
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]

    __call__ = predict
