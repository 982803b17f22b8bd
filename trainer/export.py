"""ONNX export of a trained generator, with its model card, and a torch vs ONNX Runtime parity check.

The file is self-contained (TorchScript exporter, ``dynamo=False``, opset 17):
input ``y_t`` float32 (N, 5, 32, 32), output ``exemplars`` float32 (N, K, 7),
the batch axis dynamic; the card (``service.inference.ModelCard``) is stored
in ``metadata_props``. After writing, the file is loaded through the serving
class ``service.inference.Generator`` and compared with torch on random y_t.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Sequence

import numpy as np
import torch
from torch import nn

from service import encoding
from service.camera import DEFAULT_CAMERA, DEFAULT_DEPTH_RANGE
from service.inference import INPUT_NAME, INPUT_SHAPE, OUTPUT_NAME, Generator, ModelCard

OPSET: Final = 17
PARITY_ATOL: Final = 1e-4
MAX_FILE_BYTES: Final = 8 * 1024 * 1024


class ExportError(RuntimeError):
    """The exported model is wrong: parity with torch fails, the card does not read back, or it is too big."""


@dataclass(frozen=True)
class ExportReport:
    path: Path
    size_bytes: int
    max_abs_diff: float
    batch_sizes: tuple[int, ...]


def build_card(
    name: str,
    version: str,
    joint_names: Sequence[str],
    joint_limits: np.ndarray,
    config: Any = None,
    dataset: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    camera: dict[str, Any] | None = None,
    depth_range: tuple[float, float] | None = None,
    k: int | None = None,
    diffusion_t: int | None = None,
) -> ModelCard:
    """A model card for a generator trained with ``config`` (a ``trainer.wgan.WGANConfig`` or None).

    k and diffusion_t default to config.k / config.inference_t; camera and
    depth range default to the training camera of ``service.camera``.
    """
    hp = config.to_dict() if hasattr(config, "to_dict") else dict(config or {})
    t = int(diffusion_t if diffusion_t is not None else hp.get("inference_t", 25))
    return ModelCard(
        name=name,
        version=version,
        joint_names=tuple(joint_names),
        joint_limits=tuple(map(tuple, np.asarray(joint_limits, dtype=np.float64).tolist())),
        k=int(k if k is not None else hp.get("k", encoding.EXEMPLAR_ROWS)),
        diffusion_t=t,
        beta_hat_t=float(encoding.beta_hat(t)),
        camera=camera if camera is not None else DEFAULT_CAMERA.to_dict(),
        depth_range=tuple(depth_range if depth_range is not None else DEFAULT_DEPTH_RANGE),
        dataset=dict(dataset or {"digest": "", "size": 0}),
        hyperparameters=hp,
        metrics=dict(metrics or {}),
    )


def _parity_inputs(rng: np.random.Generator, batch_sizes: Sequence[int], t: int) -> list[np.ndarray]:
    """Random y_t as the service makes them: diffused uniform images (and raw noise for the tails)."""
    out = []
    for n in batch_sizes:
        y0 = rng.uniform(0, 1, (n, *INPUT_SHAPE)).astype(np.float32)
        out.append(encoding.diffuse(y0, float(encoding.beta_hat(t)), rng.standard_normal(y0.shape, dtype=np.float32)))
    out.append(rng.standard_normal((3, *INPUT_SHAPE), dtype=np.float32) * 2.0)
    return out


def export_onnx(
    generator: nn.Module,
    card: ModelCard,
    path: str | os.PathLike,
    atol: float = PARITY_ATOL,
    batch_sizes: Sequence[int] = (1, 8, 33),
    seed: int = 0,
) -> ExportReport:
    """Write ``generator`` (y_t (N,5,32,32) -> (N,K,7)) to ``path`` with ``card`` and check it.

    Raises :class:`ExportError` when the ONNX output differs from torch by more
    than ``atol`` (max abs), the card does not read back, or the file exceeds
    a few MB. The file is written atomically (nothing at ``path`` on failure).
    """
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    was_training = generator.training
    generator.eval()
    dummy = torch.rand(2, *INPUT_SHAPE)
    with torch.no_grad():
        probe = generator(dummy)
    if tuple(probe.shape) != (2, card.k, encoding.N_JOINTS):
        raise ExportError(f"generator output {tuple(probe.shape)} does not match the card's K={card.k}")
    fd, tmp_name = tempfile.mkstemp(suffix=".onnx.tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(
                generator,
                (dummy,),
                str(tmp),
                input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME],
                dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
                opset_version=OPSET,
                do_constant_folding=True,
                dynamo=False,
            )
        model = onnx.load(str(tmp))
        del model.metadata_props[:]
        onnx.helper.set_model_props(model, card.metadata())
        model.producer_name = "ganplan"
        model.doc_string = f"GANPlan exemplar generator {card.name} {card.version}"
        onnx.checker.check_model(model)
        onnx.save(model, str(tmp))
        size = tmp.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ExportError(f"exported model is {size / 2**20:.1f} MiB, above {MAX_FILE_BYTES / 2**20:.0f} MiB")
        max_diff = parity(generator, tmp, card, atol=atol, batch_sizes=batch_sizes, seed=seed)
        os.replace(tmp, path)
        os.chmod(path, 0o644)  # mkstemp makes 0600; the serving image runs as another user
    finally:
        tmp.unlink(missing_ok=True)
        generator.train(was_training)
    return ExportReport(path=path, size_bytes=size, max_abs_diff=max_diff, batch_sizes=tuple(batch_sizes))


def parity(
    generator: nn.Module,
    onnx_path: str | os.PathLike,
    card: ModelCard | None = None,
    atol: float = PARITY_ATOL,
    batch_sizes: Sequence[int] = (1, 8, 33),
    seed: int = 0,
) -> float:
    """Max abs difference torch vs ONNX Runtime (through ``service.inference.Generator``) on random y_t.

    Also checks that the card reads back equal to ``card``. Raises :class:`ExportError`.
    """
    served = Generator(onnx_path)
    if card is not None and served.card.to_json() != card.to_json():
        raise ExportError("the model card read back from the ONNX file differs from the one written")
    generator.eval()
    max_diff = 0.0
    for y_t in _parity_inputs(np.random.default_rng(seed), batch_sizes, served.card.diffusion_t):
        with torch.no_grad():
            ref = generator(torch.from_numpy(y_t)).numpy()
        got = served.run(y_t)
        max_diff = max(max_diff, float(np.max(np.abs(ref - got))))
    if not max_diff <= atol:
        raise ExportError(f"ONNX Runtime differs from torch by {max_diff:.3g} (> {atol:g})")
    return max_diff
