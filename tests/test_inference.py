"""service.inference: model card in ONNX metadata, robot check, proposals, typed errors.

The ONNX models here are tests/tiny_model.py's linear generator, built with
onnx.helper (no torch), so these tests exercise the serving side alone; its
output is computed by hand (tiny_model.by_hand) where a test needs the values.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnx  # the [train] extra, which `make test` always installs: without it this module fails
import pytest

from service import encoding
from service.inference import (
    CARD_KEY,
    CardError,
    Generator,
    InferenceInputError,
    ModelCard,
    ModelLoadError,
    ModelMismatch,
    check_card,
    read_card,
)

from . import tiny_model
from .tiny_model import linear_generator as linear_model

JOINTS = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")
LIMITS = np.array(
    [[-1.7016, 1.7016], [-2.147, 1.047], [-3.0541, 3.0541], [-0.05, 2.618], [-3.059, 3.059], [-1.5707, 2.094], [-3.059, 3.059]]
)
K = encoding.EXEMPLAR_ROWS


def make_card(**kw) -> ModelCard:
    base = dict(
        name="test-gen",
        version="0.0.1",
        joint_names=JOINTS,
        joint_limits=LIMITS.tolist(),
        camera={"width": 640, "height": 480, "k": [1.0, 0, 320, 0, 1.0, 240, 0, 0, 1],
                "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}},
        dataset={"digest": "sha256:abc", "size": 10},
        hyperparameters={"lr": 2e-4},
        metrics={"val_l2": 0.1},
    )
    base.update(kw)
    return ModelCard(**base)


@pytest.fixture(scope="module")
def card() -> ModelCard:
    return make_card()


@pytest.fixture(scope="module")
def model_path(tmp_path_factory, card):
    p = tmp_path_factory.mktemp("models") / "gen.onnx"
    onnx.save(linear_model(card), str(p))
    return p


@pytest.fixture(scope="module")
def gen(model_path) -> Generator:
    return Generator(model_path, joint_names=JOINTS, joint_limits=LIMITS)


@pytest.fixture()
def y0() -> np.ndarray:
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 1, (5, 32, 32)).astype(np.float32)
    img[4] = encoding.condition_channel(np.zeros(7), np.full(7, 0.5), LIMITS)
    return img


# ------------------------------------------------------------------ card


def test_card_reads_back_from_onnx_metadata(model_path, card):
    back = read_card(model_path)
    assert back == card
    assert back.k == K and back.input_shape == (5, 32, 32)
    assert back.beta_hat_t == pytest.approx(float(encoding.beta_hat(back.diffusion_t)))
    meta = {p.key: p.value for p in onnx.load(str(model_path)).metadata_props}
    assert json.loads(meta[CARD_KEY])["name"] == "test-gen"
    assert meta["ganplan_version"] == "0.0.1" and meta["ganplan_k"] == str(K)


def test_check_card_refuses_another_robot(card):
    check_card(card, JOINTS, LIMITS)  # the same robot passes
    with pytest.raises(ModelMismatch, match="joints"):
        check_card(card, JOINTS[::-1], LIMITS)
    with pytest.raises(ModelMismatch, match="joints"):
        check_card(card, ("left_s0",) + JOINTS[1:], LIMITS)
    other = LIMITS.copy()
    other[3, 1] = 2.5
    with pytest.raises(ModelMismatch, match="right_e1"):
        check_card(card, JOINTS, other)


def test_generator_refuses_mismatched_robot(model_path):
    other = LIMITS.copy()
    other[0] *= 0.5
    with pytest.raises(ModelMismatch):
        Generator(model_path, joint_names=JOINTS, joint_limits=other)


@pytest.mark.parametrize(
    "change",
    [
        {"joint_limits": LIMITS[:6].tolist()},
        {"joint_limits": LIMITS[:, ::-1].tolist()},
        {"joint_names": JOINTS[:6]},
        {"input_shape": (5, 64, 64)},
        {"diffusion_t": 0},
        {"beta_hat_t": 1.5},
        {"depth_range": (4.0, 0.3)},
        {"k": 0},
    ],
)
def test_card_validation(change):
    with pytest.raises(CardError):
        make_card(**change)


def test_card_json_round_trip_and_garbage(card):
    assert ModelCard.from_json(card.to_json()) == card
    with pytest.raises(CardError):
        ModelCard.from_json("{not json")
    with pytest.raises(CardError):
        ModelCard.from_dict({"name": "x"})


# ------------------------------------------------------------------ load errors


def test_missing_model_file(tmp_path):
    with pytest.raises(ModelLoadError, match="not found"):
        Generator(tmp_path / "nope.onnx")


def test_corrupt_model_file(tmp_path):
    p = tmp_path / "bad.onnx"
    p.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ModelLoadError):
        Generator(p)
    with pytest.raises(ModelLoadError):
        read_card(p)


def test_model_without_card(tmp_path):
    p = tmp_path / "nocard.onnx"
    onnx.save(linear_model(None), str(p))
    with pytest.raises(ModelLoadError, match="card"):
        Generator(p)


def test_model_with_wrong_graph(tmp_path, card):
    p = tmp_path / "wrong_in.onnx"
    onnx.save(linear_model(card, in_shape=(4, 32, 32)), str(p))
    with pytest.raises(ModelLoadError, match="input shape"):
        Generator(p)
    p2 = tmp_path / "wrong_k.onnx"
    onnx.save(linear_model(card, k=K + 1), str(p2))
    with pytest.raises(ModelLoadError, match="output shape"):
        Generator(p2)


# ------------------------------------------------------------------ proposals


def test_propose_shape_and_warm_up(gen, y0):
    assert gen.warm_up() > 0 and gen.warmed
    out = gen.propose(y0, 8, np.random.default_rng(0))
    assert out.shape == (8, K, 7) and out.dtype == np.float32
    assert gen.propose(y0, 1, np.random.default_rng(0)).shape == (1, K, 7)


def test_propose_is_deterministic_for_a_seed_and_varies_with_eps(gen, y0):
    a = gen.propose(y0, 4, np.random.default_rng(42))
    b = gen.propose(y0, 4, np.random.default_rng(42))
    c = gen.propose(y0, 4, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    # each proposal in one batch has its own eps
    assert not np.allclose(a[0], a[1])


def test_propose_uses_the_encoding_diffusion(gen, y0):
    """propose(y0, n, rng): eps ~ N(0, I) drawn from rng as (n, 5, 32, 32) float32, y_t = sqrt(b) y0 +
    sqrt(1 - b) eps with b = beta_hat_t of the card (DDPM's prod(1 - beta_s), s <= t, linear schedule
    1e-4..0.02 over 1000 steps), then the generator: all of it by hand here."""
    n = 3
    t = gen.card.diffusion_t
    b = np.prod(1.0 - np.linspace(1e-4, 0.02, 1000)[:t])
    assert gen.card.beta_hat_t == pytest.approx(b, rel=1e-9)
    eps = np.random.default_rng(5).standard_normal((n, 5, 32, 32), dtype=np.float32)
    y_t = np.sqrt(b) * y0[None].astype(np.float64) + np.sqrt(1.0 - b) * eps
    expected = tiny_model.by_hand(y_t)
    np.testing.assert_allclose(gen.propose(y0, n, np.random.default_rng(5)), expected, rtol=0, atol=2e-5)


def test_a_clean_condition_card_diffuses_the_image_channels_only(tmp_path, y0):
    """A card whose hyper-parameters say clean_condition: the model sees channel 4 exactly as encoded."""
    card = make_card(hyperparameters={"lr": 2e-4, "clean_condition": True})
    path = tmp_path / "clean.onnx"
    onnx.save(linear_model(card), str(path))
    g = Generator(path, joint_names=JOINTS, joint_limits=LIMITS)
    seen = []
    run = g.run
    g.run = lambda y_t: (seen.append(np.array(y_t)), run(y_t))[1]
    g.propose(y0, 3, np.random.default_rng(5))
    y_t = seen[0]
    np.testing.assert_array_equal(y_t[:, 4], np.broadcast_to(y0[4], y_t[:, 4].shape))
    assert np.abs(y_t[:, :4] - np.sqrt(g.card.beta_hat_t) * y0[None, :4]).max() > 0.1  # images still diffused
    eps = np.random.default_rng(5).standard_normal((3, 5, 32, 32), dtype=np.float32)
    b = g.card.beta_hat_t
    np.testing.assert_allclose(y_t[:, :4], np.sqrt(b) * y0[None, :4] + np.sqrt(1.0 - b) * eps[:, :4], atol=1e-5)
    assert np.abs(np.sqrt(b) * y0[4] + np.sqrt(1.0 - b) * eps[:, 4] - y_t[:, 4]).max() > 0.1  # what it did not do


def test_exemplars_are_radians_within_limits(gen, y0):
    q = gen.exemplars(y0, 5, np.random.default_rng(1))
    assert q.shape == (5, K, 7)
    assert np.all(q >= LIMITS[:, 0] - 1e-9) and np.all(q <= LIMITS[:, 1] + 1e-9)
    m = gen.propose(y0, 5, np.random.default_rng(1))
    np.testing.assert_allclose(q, LIMITS[:, 0] + m * (LIMITS[:, 1] - LIMITS[:, 0]), atol=1e-5)  # radians by hand


@pytest.mark.parametrize(
    "bad_y0",
    [np.zeros((5, 32)), np.zeros((4, 32, 32)), np.zeros((1, 5, 32, 32)), np.full((5, 32, 32), np.nan),
     np.full((5, 32, 32), 3.0), "not an array"],
)
def test_bad_y0_raises(gen, bad_y0):
    with pytest.raises(InferenceInputError):
        gen.propose(bad_y0, 2, np.random.default_rng(0))


@pytest.mark.parametrize("bad_n", [0, -1, 10_000, 2.5, True, "3"])
def test_bad_n_raises(gen, y0, bad_n):
    with pytest.raises(InferenceInputError):
        gen.propose(y0, bad_n, np.random.default_rng(0))


def test_bad_rng_and_raw_input_raise(gen, y0):
    with pytest.raises(InferenceInputError):
        gen.propose(y0, 2, 7)
    with pytest.raises(InferenceInputError):
        gen.run(np.zeros((2, 5, 16, 16), np.float32))


def test_inference_module_does_not_import_torch():
    code = "import sys, service.inference; sys.exit(1 if 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
