"""The generator at serving time: model card, ONNX Runtime session, proposals.

The shipped generator is one self-contained ONNX file. Its graph takes
``y_t`` float32 (N, 5, 32, 32) with a dynamic batch axis and returns
``exemplars`` float32 (N, K, 7) in [0, 1]. Everything the service must know
about the model (robot it was trained for, K, diffusion step, camera, dataset,
metrics) travels inside the same file as the *model card*, stored in the ONNX
``metadata_props``: key ``ganplan_card`` holds the card as JSON, a few flat
keys (``ganplan_name``, ``ganplan_version``, ...) repeat the headline fields
for tools that only list metadata.

This module is the single source of the card schema. It never imports torch.

Typical use::

    gen = Generator(path, joint_names=robot.joint_names, joint_limits=robot.joint_limits)
    gen.warm_up()
    q_bar = gen.exemplars(y0, n=8, rng=np.random.default_rng(seed))  # (8, K, 7) rad
"""

from __future__ import annotations

import json
import numbers
import os
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Final, Sequence

import numpy as np

from service import encoding

CARD_KEY: Final = "ganplan_card"
CARD_SCHEMA: Final = 1
INPUT_NAME: Final = "y_t"
OUTPUT_NAME: Final = "exemplars"
INPUT_SHAPE: Final = (encoding.CHANNELS, encoding.IMAGE_SIZE, encoding.IMAGE_SIZE)
DEFAULT_DIFFUSION_T: Final = 25
# Upper bound on proposals in one call (memory guard: 256 x 5 x 32 x 32 floats = 5 MB).
MAX_PROPOSALS: Final = 256


class InferenceError(Exception):
    """Base class of everything this module raises."""


class CardError(InferenceError, ValueError):
    """A model card is malformed (missing field, wrong shape, out-of-range value)."""


class ModelLoadError(InferenceError):
    """The model file is missing, unreadable, not ONNX, or lacks a valid card / the expected graph."""


class ModelMismatch(InferenceError):
    """The model card describes another robot (joint names or limits differ)."""


class InferenceInputError(InferenceError, ValueError):
    """An argument of :meth:`Generator.propose` is malformed (shape, NaN, n, rng)."""


# --------------------------------------------------------------------------- card


def _utc_now() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


@dataclass(frozen=True)
class ModelCard:
    """What a generator is, and what it was trained for.

    joint_limits: (7, 2) [lower, upper] radians, in ``joint_names`` order.
    k: rows of the exemplar matrix. input_shape: (5, 32, 32).
    diffusion_t: the fixed forward-diffusion step used at inference, and
    beta_hat_t = encoding.beta_hat(diffusion_t) (stored so the service needs no
    schedule). camera: as on the wire ``{width, height, k[9], pose{position,
    orientation (x, y, z, w)}}``. depth_range: (min, max) metres used to
    normalise the depth channel. dataset: at least ``digest`` and ``size``.
    hyperparameters, metrics: free-form JSON objects.
    """

    name: str
    version: str
    joint_names: tuple[str, ...]
    joint_limits: tuple[tuple[float, float], ...]
    k: int = encoding.EXEMPLAR_ROWS
    input_shape: tuple[int, int, int] = INPUT_SHAPE
    diffusion_t: int = DEFAULT_DIFFUSION_T
    beta_hat_t: float = field(default_factory=lambda: float(encoding.beta_hat(DEFAULT_DIFFUSION_T)))
    camera: dict[str, Any] = field(default_factory=dict)
    depth_range: tuple[float, float] = (0.3, 4.0)
    dataset: dict[str, Any] = field(default_factory=lambda: {"digest": "", "size": 0})
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    created: str = field(default_factory=_utc_now)
    schema: int = CARD_SCHEMA

    def __post_init__(self) -> None:
        # Normalise containers (lists from JSON -> tuples) and validate.
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        try:
            names = tuple(str(n) for n in self.joint_names)
            lim = np.asarray(self.joint_limits, dtype=np.float64)
            shape = tuple(int(s) for s in self.input_shape)
            depth = tuple(float(d) for d in self.depth_range)
            k = int(self.k)
            t = int(self.diffusion_t)
            b = float(self.beta_hat_t)
        except (TypeError, ValueError) as exc:
            raise CardError(f"model card has a malformed field: {exc}") from exc
        if len(names) != encoding.N_JOINTS or len(set(names)) != len(names):
            raise CardError(f"model card needs {encoding.N_JOINTS} distinct joint names, got {names}")
        if lim.shape != (encoding.N_JOINTS, 2) or not np.all(np.isfinite(lim)) or not np.all(lim[:, 1] > lim[:, 0]):
            raise CardError("model card joint_limits must be (7, 2) finite [lower, upper] with upper > lower")
        if shape != INPUT_SHAPE:
            raise CardError(f"model card input_shape {shape} differs from the encoding's {INPUT_SHAPE}")
        if not 1 <= k <= 1024:
            raise CardError(f"model card k={k} out of range")
        if not 1 <= t <= encoding.DIFFUSION_STEPS:
            raise CardError(f"model card diffusion_t={t} outside [1, {encoding.DIFFUSION_STEPS}]")
        if not (0.0 < b <= 1.0):
            raise CardError(f"model card beta_hat_t={b} outside (0, 1]")
        if len(depth) != 2 or not depth[1] > depth[0]:
            raise CardError("model card depth_range must be (min, max) with max > min")
        for name in ("camera", "dataset", "hyperparameters", "metrics"):
            if not isinstance(getattr(self, name), dict):
                raise CardError(f"model card field {name!r} must be an object")
        if not str(self.name) or not str(self.version):
            raise CardError("model card needs a name and a version")
        set_("joint_names", names)
        set_("joint_limits", tuple((float(a), float(c)) for a, c in lim))
        set_("input_shape", shape)
        set_("depth_range", depth)
        set_("k", k)
        set_("diffusion_t", t)
        set_("beta_hat_t", b)
        set_("name", str(self.name))
        set_("version", str(self.version))
        set_("created", str(self.created))

    @property
    def limits_array(self) -> np.ndarray:
        """Joint limits as a (7, 2) float64 array."""
        return np.asarray(self.joint_limits, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists); also the body of ``GET /v1/model``."""
        d = asdict(self)
        d["joint_names"] = list(self.joint_names)
        d["joint_limits"] = [list(r) for r in self.joint_limits]
        d["input_shape"] = list(self.input_shape)
        d["depth_range"] = list(self.depth_range)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, allow_nan=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelCard":
        if not isinstance(d, dict):
            raise CardError("model card must be a JSON object")
        known = set(cls.__dataclass_fields__)
        missing = {"name", "version", "joint_names", "joint_limits"} - set(d)
        if missing:
            raise CardError(f"model card lacks {sorted(missing)}")
        schema = int(d.get("schema", CARD_SCHEMA))
        if schema > CARD_SCHEMA:
            raise CardError(f"model card schema {schema} is newer than this service understands ({CARD_SCHEMA})")
        return cls(**{key: value for key, value in d.items() if key in known})

    @classmethod
    def from_json(cls, text: str) -> "ModelCard":
        try:
            d = json.loads(text)
        except (TypeError, ValueError) as exc:
            raise CardError(f"model card is not valid JSON: {exc}") from exc
        return cls.from_dict(d)

    def metadata(self) -> dict[str, str]:
        """The ONNX ``metadata_props`` entries for this card (string -> string)."""
        return {
            CARD_KEY: self.to_json(),
            "ganplan_name": self.name,
            "ganplan_version": self.version,
            "ganplan_created": self.created,
            "ganplan_k": str(self.k),
            "ganplan_diffusion_t": str(self.diffusion_t),
            "ganplan_joint_names": ",".join(self.joint_names),
            "ganplan_dataset_digest": str(self.dataset.get("digest", "")),
        }

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> "ModelCard":
        if CARD_KEY not in meta:
            raise CardError(f"model has no {CARD_KEY!r} entry in its metadata")
        return cls.from_json(meta[CARD_KEY])


def check_card(card: ModelCard, joint_names: Sequence[str], joint_limits: np.ndarray, atol: float = 1e-6) -> None:
    """Refuse a model trained for another robot.

    joint_names: the robot's 7 names in order; joint_limits: (7, 2) radians.
    Raises :class:`ModelMismatch` naming the first difference.
    """
    names = tuple(str(n) for n in joint_names)
    if names != card.joint_names:
        raise ModelMismatch(f"model {card.name} {card.version} was trained for joints {list(card.joint_names)}, robot has {list(names)}")
    lim = np.asarray(joint_limits, dtype=np.float64)
    if lim.shape != card.limits_array.shape:
        raise ModelMismatch(f"robot joint_limits have shape {lim.shape}, model card has {card.limits_array.shape}")
    diff = np.abs(lim - card.limits_array)
    if not np.all(diff <= atol):
        i = int(np.argmax(diff.max(axis=1)))
        raise ModelMismatch(
            f"model {card.name} {card.version}: joint {names[i]} limits {list(card.joint_limits[i])} "
            f"differ from the robot's {lim[i].tolist()}"
        )


# --------------------------------------------------------------------------- session


def _session_options(intra_op_threads: int, allow_spinning: bool):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(intra_op_threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    if not allow_spinning:
        # Planning workers share cores: do not let idle ORT threads busy-wait.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def _open_session(path: str | os.PathLike, intra_op_threads: int = 1, allow_spinning: bool = False):
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise ModelLoadError(f"model file not found: {p}")
    try:
        return ort.InferenceSession(
            str(p), sess_options=_session_options(intra_op_threads, allow_spinning), providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # ORT raises its own types (InvalidProtobuf, Fail, ...)
        raise ModelLoadError(f"cannot load model {p.name}: {type(exc).__name__}: {exc}") from exc


def _card_of(session, path: str | os.PathLike) -> ModelCard:
    meta = dict(session.get_modelmeta().custom_metadata_map)
    try:
        return ModelCard.from_metadata(meta)
    except CardError as exc:
        raise ModelLoadError(f"model {Path(path).name} has no valid model card: {exc}") from exc


def read_card(path: str | os.PathLike) -> ModelCard:
    """The model card of an ONNX generator file. Raises :class:`ModelLoadError`."""
    return _card_of(_open_session(path), path)


class Generator:
    """An ONNX generator ready to propose exemplar matrices.

    path: the .onnx file; joint_names, joint_limits ((7, 2) rad): the robot's,
    checked against the card when given (:class:`ModelMismatch`).
    intra_op_threads: ORT threads per session (1 suits one planning worker per
    core); execution is sequential, idle threads do not spin unless
    ``allow_spinning``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        joint_names: Sequence[str] | None = None,
        joint_limits: np.ndarray | None = None,
        intra_op_threads: int = 1,
        allow_spinning: bool = False,
    ) -> None:
        if not isinstance(intra_op_threads, numbers.Integral) or intra_op_threads < 0:
            raise ValueError("intra_op_threads must be an integer >= 0 (0 = ORT default)")
        self.path = Path(path)
        self.intra_op_threads = int(intra_op_threads)
        self._session = _open_session(self.path, self.intra_op_threads, allow_spinning)
        self.card = _card_of(self._session, self.path)
        if (joint_names is None) != (joint_limits is None):
            raise ValueError("give both joint_names and joint_limits, or neither")
        if joint_names is not None:
            check_card(self.card, joint_names, joint_limits)
        self._check_graph()
        self.warmed = False
        self.warm_up_ms: float | None = None

    def _check_graph(self) -> None:
        ins, outs = self._session.get_inputs(), self._session.get_outputs()
        if len(ins) != 1 or ins[0].name != INPUT_NAME:
            raise ModelLoadError(f"model must have one input {INPUT_NAME!r}, has {[i.name for i in ins]}")
        if not any(o.name == OUTPUT_NAME for o in outs):
            raise ModelLoadError(f"model must have an output {OUTPUT_NAME!r}, has {[o.name for o in outs]}")
        if ins[0].type != "tensor(float)":
            raise ModelLoadError(f"model input must be float32, is {ins[0].type}")
        shape = ins[0].shape
        if len(shape) != 4 or tuple(shape[1:]) != INPUT_SHAPE:
            raise ModelLoadError(f"model input shape {shape} is not (N, {', '.join(map(str, INPUT_SHAPE))})")
        out = next(o for o in outs if o.name == OUTPUT_NAME)
        if len(out.shape) != 3 or tuple(out.shape[1:]) != (self.card.k, encoding.N_JOINTS):
            raise ModelLoadError(f"model output shape {out.shape} is not (N, {self.card.k}, {encoding.N_JOINTS})")

    @property
    def k(self) -> int:
        return self.card.k

    def run(self, y_t: np.ndarray) -> np.ndarray:
        """Raw model call: y_t (N, 5, 32, 32) float32 -> (N, K, 7) float32 (not clipped)."""
        y_t = np.ascontiguousarray(y_t, dtype=np.float32)
        if y_t.ndim != 4 or y_t.shape[1:] != INPUT_SHAPE or y_t.shape[0] < 1:
            raise InferenceInputError(f"y_t must be (N>=1, 5, 32, 32), got {y_t.shape}")
        (out,) = self._session.run([OUTPUT_NAME], {INPUT_NAME: y_t})
        if out.shape != (y_t.shape[0], self.card.k, encoding.N_JOINTS):
            raise InferenceError(f"model returned shape {out.shape}, expected {(y_t.shape[0], self.card.k, 7)}")
        return out

    def propose(self, y0: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """n exemplar matrices for one RGB-D+ image (Algorithm 1, lines 3-4).

        y0: (5, 32, 32) float in [0, 1] from ``encoding.encode_frame``; n: 1..MAX_PROPOSALS;
        rng: draws eps ~ N(0, I) per proposal, y_t = diffuse(y0, card.beta_hat_t, eps),
        all n in one batch (the condition channel kept exact when the card's
        hyper-parameters say ``clean_condition``). Returns (n, K, 7) float32 in [0, 1] (scaled joints).
        """
        y0 = self._check_y0(y0)
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not 1 <= n <= MAX_PROPOSALS:
            raise InferenceInputError(f"n must be an integer in [1, {MAX_PROPOSALS}], got {n!r}")
        if not isinstance(rng, np.random.Generator):
            raise InferenceInputError("rng must be a numpy.random.Generator")
        eps = rng.standard_normal((int(n), *INPUT_SHAPE), dtype=np.float32)
        clean = bool(self.card.hyperparameters.get("clean_condition", False))  # trained so (beyond the paper)
        y_t = encoding.diffuse(y0[None], self.card.beta_hat_t, eps, clean_condition=clean)
        out = self.run(y_t)
        if not np.all(np.isfinite(out)):
            raise InferenceError("model produced non-finite exemplars")
        return np.clip(out, 0.0, 1.0)

    def exemplars(self, y0: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """Like :meth:`propose`, in joint space: (n, K, 7) float64 radians within the card's limits."""
        return encoding.matrix_to_exemplars(self.propose(y0, n, rng), self.card.limits_array)

    def warm_up(self, batch_sizes: Sequence[int] = (1, 8), repeats: int = 3) -> float:
        """Run the model a few times so the first request pays no allocation cost.

        Returns the mean latency of the last batch size in milliseconds.
        """
        rng = np.random.default_rng(0)
        y0 = np.full(INPUT_SHAPE, 0.5, dtype=np.float32)
        ms = 0.0
        for n in batch_sizes:
            for _ in range(max(1, repeats)):
                t0 = time.perf_counter()
                self.propose(y0, int(n), rng)
                ms = (time.perf_counter() - t0) * 1e3
        self.warmed = True
        self.warm_up_ms = ms
        return ms

    def _check_y0(self, y0: np.ndarray) -> np.ndarray:
        try:
            a = np.asarray(y0, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise InferenceInputError(f"y0 is not a numeric array: {exc}") from exc
        if a.shape != INPUT_SHAPE:
            raise InferenceInputError(f"y0 must have shape {INPUT_SHAPE}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InferenceInputError("y0 contains NaN or infinite values")
        if a.min() < -1e-4 or a.max() > 1.0 + 1e-4:
            raise InferenceInputError("y0 values must lie in [0, 1] (use encoding.encode_frame)")
        return a

    def __repr__(self) -> str:
        return f"Generator({self.card.name} {self.card.version}, k={self.card.k}, t={self.card.diffusion_t}, threads={self.intra_op_threads})"
