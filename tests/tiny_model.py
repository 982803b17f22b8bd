"""The tests' one tiny ONNX generator: y_t (N, 5, 32, 32) -> sigmoid(flatten(y_t) @ W + b) as (N, K, 7).

Built with onnx.helper (no torch), so the serving side is tested alone. ``weights`` gives the
same W and b the graph holds, so a test can compute the generator's output by hand.
onnx is part of the [train] extra, which ``make test`` always installs.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from service.encoding import EXEMPLAR_ROWS
from service.inference import INPUT_SHAPE, ModelCard


def weights(in_shape=INPUT_SHAPE, k: int = EXEMPLAR_ROWS, seed: int = 0, scale: float = 0.05):
    """(W (D, k*7), b (k*7,)) float32 of the generator built with the same arguments (D = prod(in_shape))."""
    d = int(np.prod(in_shape))
    w = (np.random.default_rng(seed).standard_normal((d, k * 7)) * scale).astype(np.float32)
    return w, np.zeros(k * 7, np.float32)


def linear_generator(card: ModelCard | None, in_shape=INPUT_SHAPE, k: int = EXEMPLAR_ROWS, seed: int = 0,
                     scale: float = 0.05) -> onnx.ModelProto:
    """The generator as an ONNX model, ``card`` in its metadata (None: no card)."""
    w, b = weights(in_shape, k, seed, scale)
    nodes = [
        helper.make_node("Flatten", ["y_t"], ["flat"], axis=1),
        helper.make_node("MatMul", ["flat", "W"], ["mm"]),
        helper.make_node("Add", ["mm", "B"], ["lin"]),
        helper.make_node("Sigmoid", ["lin"], ["sig"]),
        helper.make_node("Reshape", ["sig", "shape"], ["exemplars"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("y_t", TensorProto.FLOAT, ["N", *in_shape])],
        [helper.make_tensor_value_info("exemplars", TensorProto.FLOAT, ["N", k, 7])],
        [numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B"),
         numpy_helper.from_array(np.array([-1, k, 7], np.int64), "shape")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if card is not None:
        helper.set_model_props(model, card.metadata())
    return model


def by_hand(y_t: np.ndarray, in_shape=INPUT_SHAPE, k: int = EXEMPLAR_ROWS, seed: int = 0,
            scale: float = 0.05) -> np.ndarray:
    """What the generator computes for y_t (N, *in_shape), in numpy: (N, k, 7) float64."""
    w, b = weights(in_shape, k, seed, scale)
    lin = np.asarray(y_t, np.float64).reshape(len(y_t), -1) @ w.astype(np.float64) + b
    return (1.0 / (1.0 + np.exp(-lin))).reshape(len(y_t), k, 7)
