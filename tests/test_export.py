"""trainer.export: ONNX file with the model card, torch vs ONNX Runtime parity, served by service.inference."""

from __future__ import annotations

import numpy as np
import onnx  # the [train] extra, which `make test` always installs: without it this module fails
import pytest
import torch

from service import encoding
from service.inference import Generator, ModelMismatch, read_card
from trainer.export import MAX_FILE_BYTES, ExportError, build_card, export_onnx, parity
from trainer.models import ExemplarGenerator
from trainer.wgan import WGANConfig

JOINTS = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")
LIMITS = np.array(
    [[-1.7016, 1.7016], [-2.147, 1.047], [-3.0541, 3.0541], [-0.05, 2.618], [-3.059, 3.059], [-1.5707, 2.094], [-3.059, 3.059]]
)


def random_generator(cfg: WGANConfig, seed: int) -> ExemplarGenerator:
    """A generator whose every path is live (the line prior zero-initialises the last layers)."""
    torch.manual_seed(seed)
    g = ExemplarGenerator(cfg.k, cfg.width, cfg.hidden, cfg.line_prior)
    for layer in (g.head[-1], g.skip):
        torch.nn.init.normal_(layer.weight, std=0.1)
    return g


def card_for(config: WGANConfig, **kw):
    return build_card("ganplan-test", "0.1.0", JOINTS, LIMITS, config,
                      dataset={"digest": "sha256:0", "size": 48, "worlds": 4}, metrics={"val_l2": 0.2}, **kw)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    cfg = WGANConfig(width=8, hidden=32, inference_t=30)
    g = random_generator(cfg, 0)
    card = card_for(cfg)
    path = tmp_path_factory.mktemp("export") / "gen.onnx"
    return g, card, export_onnx(g, card, path)


def test_export_parity_and_card(exported):
    g, card, report = exported
    assert report.max_abs_diff <= 1e-4
    assert report.path.is_file() and report.size_bytes == report.path.stat().st_size
    back = read_card(report.path)
    assert back == card
    assert back.diffusion_t == 30 and back.beta_hat_t == pytest.approx(float(encoding.beta_hat(30)))
    assert back.hyperparameters["gp_lambda"] == 10.0 and back.dataset["size"] == 48
    assert back.camera["width"] == 640 and len(back.camera["k"]) == 9


def test_exported_graph_contract(exported):
    _, _, report = exported
    m = onnx.load(str(report.path))
    assert [i.name for i in m.graph.input] == ["y_t"] and [o.name for o in m.graph.output] == ["exemplars"]
    dims = m.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [5, 32, 32]
    assert max(op.version for op in m.opset_import if op.domain in ("", "ai.onnx")) == 17
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in m.graph.initializer)


def test_served_generator_matches_torch(exported):
    g, card, report = exported
    served = Generator(report.path, joint_names=JOINTS, joint_limits=LIMITS)
    y0 = np.random.default_rng(0).uniform(0, 1, (5, 32, 32)).astype(np.float32)
    out = served.propose(y0, 8, np.random.default_rng(1))
    eps = np.random.default_rng(1).standard_normal((8, 5, 32, 32), dtype=np.float32)
    with torch.no_grad():
        ref = g(torch.from_numpy(encoding.diffuse(y0[None], card.beta_hat_t, eps))).numpy()
    np.testing.assert_allclose(out, ref, atol=1e-4)
    other = LIMITS.copy()
    other[6] = [-1.0, 1.0]
    with pytest.raises(ModelMismatch):
        Generator(report.path, joint_names=JOINTS, joint_limits=other)


def test_parity_detects_a_different_model(exported):
    _, card, report = exported
    with pytest.raises(ExportError, match="differs from torch"):
        parity(random_generator(WGANConfig(width=8, hidden=32), 1), report.path, card)


def test_export_refuses_card_with_other_k(tmp_path):
    cfg = WGANConfig(width=4, hidden=16)
    with pytest.raises(ExportError, match="K="):
        export_onnx(ExemplarGenerator(8, 4, 16), card_for(cfg), tmp_path / "g.onnx")
    assert not (tmp_path / "g.onnx").exists()


def test_default_size_model_is_small(tmp_path):
    cfg = WGANConfig()
    report = export_onnx(random_generator(cfg, 0), card_for(cfg), tmp_path / "g.onnx",
                         batch_sizes=(1, 4))
    assert report.size_bytes < 4 * 2**20 <= MAX_FILE_BYTES
