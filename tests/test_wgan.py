"""trainer.wgan (and trainer.models, trainer.shards): models, gradient penalty on interpolates, training steps, fit/resume, shard loading."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch  # the [train] extra, which `make test` always installs: without it this module fails

from service import encoding
from trainer import shards, wgan
from trainer.models import Critic, ExemplarGenerator, count_parameters
from trainer.shards import DatasetError, load_shards, split_by_world, synthetic_data, write_shards
from trainer.wgan import (
    ResumeMismatch,
    Trainer,
    WGANConfig,
    diffuse_batch,
    fit,
    gradient_penalty,
    interpolate,
    load_generator,
)

K = encoding.EXEMPLAR_ROWS
TINY = dict(width=4, hidden=16, batch_size=16, n_critic=2, val_proposals=3, keep_checkpoints=2)


@pytest.fixture(scope="module")
def data():
    return synthetic_data(n_worlds=4, per_world=12, seed=0)


def test_models_shapes_and_size():
    g, d = ExemplarGenerator(), Critic()
    assert 200_000 <= count_parameters(g) <= 1_000_000
    y = torch.rand(3, 5, 32, 32)
    with torch.no_grad():
        x = g(y)
    assert x.shape == (3, K, 7) and float(x.min()) >= 0 and float(x.max()) <= 1
    with torch.no_grad():
        assert d(y, x).shape == (3,)


@pytest.mark.parametrize("line_prior", [True, False])
def test_generator_reads_the_condition_cells_directly(line_prior):
    torch.manual_seed(0)
    g = ExemplarGenerator(width=4, hidden=16, line_prior=line_prior)
    y = torch.rand(2, 5, 32, 32, requires_grad=True)
    g(y).sum().backward()
    grad = y.grad[:, 4].reshape(2, -1)
    assert torch.all(grad[:, : encoding.CONDITION_LENGTH].abs().sum(dim=0) > 0)
    # the condition cells carry far more weight than a typical image cell (MLP + skip paths)
    assert grad[:, :14].abs().mean() > 3 * y.grad[:, :4].abs().mean()


def test_untrained_generator_proposes_the_straight_line():
    lim = np.tile([[-1.0, 1.0]], (7, 1))
    start, goal = np.linspace(-0.8, 0.5, 7), np.linspace(0.6, -0.3, 7)
    y0 = np.random.default_rng(0).uniform(0, 1, (1, 5, 32, 32)).astype(np.float32)
    y0[0, 4] = encoding.condition_channel(start, goal, lim)
    with torch.no_grad():
        m = ExemplarGenerator()(torch.from_numpy(y0))[0].numpy()
    line = np.linspace((start + 1.0) / 2.0, (goal + 1.0) / 2.0, K)  # scaled by the limits [-1, 1] by hand
    np.testing.assert_allclose(m, line, atol=1e-5)


def test_interpolate_between_real_and_fake():
    real, fake = torch.zeros(4, K, 7), torch.ones(4, K, 7)
    alpha = torch.tensor([0.0, 0.25, 0.5, 1.0])
    x = interpolate(real, fake, alpha)
    np.testing.assert_allclose(x[:, 0, 0].numpy(), [1.0, 0.75, 0.5, 0.0])


def test_gradient_penalty_uses_interpolates():
    torch.manual_seed(0)
    real, fake = torch.rand(8, K, 7), torch.rand(8, K, 7)
    cond = torch.rand(8, 5, 32, 32)
    seen = []

    def critic(c, x):
        assert c is cond
        seen.append(x.detach().clone())
        return (x * 1.0).sum(dim=(1, 2))

    gradient_penalty(critic, cond, real, fake, generator=torch.Generator().manual_seed(1))
    (x_hat,) = seen
    # each x_hat = a*real + (1-a)*fake for a per-sample a in [0, 1], strictly between for random a
    d = (real - fake).reshape(8, -1)
    a = ((x_hat - fake).reshape(8, -1) * d).sum(1) / (d * d).sum(1)
    assert torch.all((a > 0) & (a < 1))
    a3 = a.reshape(8, 1, 1)
    np.testing.assert_allclose((a3 * real + (1 - a3) * fake).numpy(), x_hat.numpy(), atol=1e-5)
    assert not torch.allclose(x_hat, real) and not torch.allclose(x_hat, fake)


def test_gradient_penalty_zero_for_unit_lipschitz_linear_critic():
    torch.manual_seed(0)
    w = torch.randn(K, 7)
    w_unit = w / w.norm()
    real, fake, cond = torch.rand(16, K, 7), torch.rand(16, K, 7), torch.rand(16, 5, 32, 32)
    gp = gradient_penalty(lambda c, x: (x * w_unit).sum(dim=(1, 2)), cond, real, fake)
    assert float(gp) == pytest.approx(0.0, abs=1e-10)
    gp2 = gradient_penalty(lambda c, x: (x * 2 * w_unit).sum(dim=(1, 2)), cond, real, fake)
    assert float(gp2) == pytest.approx(1.0, rel=1e-5)  # (||grad|| - 1)^2 = (2 - 1)^2


def test_gradient_penalty_is_differentiable_wrt_critic():
    d = Critic(width=4, hidden=16)
    real, fake, cond = torch.rand(4, K, 7), torch.rand(4, K, 7), torch.rand(4, 5, 32, 32)
    gradient_penalty(d, cond, real, fake).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in d.parameters())


def test_training_steps_change_both_models(data):
    cfg = WGANConfig(**TINY)
    tr = Trainer(cfg)
    g0 = [p.detach().clone() for p in tr.generator.parameters()]
    d0 = [p.detach().clone() for p in tr.critic.parameters()]
    rng, tg = np.random.default_rng(0), torch.Generator().manual_seed(0)
    logs = [tr.train_step(data["y0"][:16], data["exemplars"][:16], rng, tg) for _ in range(4)]
    assert sum("generator_loss" in log for log in logs) == 2  # n_critic = 2
    assert all(np.isfinite(log["critic_loss"]) and np.isfinite(log["gradient_penalty"]) for log in logs)
    assert any(not torch.equal(a, b) for a, b in zip(g0, tr.generator.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(d0, tr.critic.parameters()))


def test_paper_settings_are_the_documented_defaults():
    cfg = WGANConfig()
    assert (cfg.gp_lambda, cfg.n_critic, cfg.batch_size, cfg.betas) == (10.0, 5, 128, (0.5, 0.9))
    assert wgan.PAPER_LR == 4e-5 and cfg.lr == wgan.DEFAULT_LR and cfg.lr_critic == wgan.DEFAULT_LR_CRITIC
    paper = WGANConfig.paper()
    assert paper.lr == 4e-5 and paper.lr_critic is None and paper.aux_l1_weight == 0 and not paper.line_prior
    opt_g, opt_d = wgan.make_optimizers(*wgan.make_models(paper), paper)
    assert opt_g.param_groups[0]["lr"] == opt_d.param_groups[0]["lr"] == 4e-5
    assert opt_d.param_groups[0]["betas"] == (0.5, 0.9)
    assert cfg.t_max == encoding.DIFFUSION_T_MAX and cfg.inference_t == 25


def test_diffuse_batch_is_the_encoding_diffusion():
    y0 = np.random.default_rng(0).uniform(0, 1, (3, 5, 32, 32)).astype(np.float32)
    t = np.array([1, 50, 100])
    got = diffuse_batch(y0, t, np.random.default_rng(9))
    eps = np.random.default_rng(9).standard_normal(y0.shape, dtype=np.float32)
    # by hand: DDPM's linear schedule beta_1..beta_1000 = 1e-4..0.02, beta_hat_t = prod_{s <= t} (1 - beta_s)
    beta_hat = np.array([np.prod(1.0 - np.linspace(1e-4, 0.02, 1000)[:n]) for n in t]).reshape(-1, 1, 1, 1)
    np.testing.assert_allclose(got, np.sqrt(beta_hat) * y0 + np.sqrt(1.0 - beta_hat) * eps, rtol=0, atol=1e-5)
    # and exactly the serving code path (one function for training and serving)
    np.testing.assert_array_equal(got, encoding.diffuse(y0, encoding.beta_hat(t).reshape(-1, 1, 1, 1), eps))


def test_shards_round_trip_and_split_by_world(tmp_path, data):
    write_shards(data, tmp_path / "ds", shard_size=20)
    assert len(list((tmp_path / "ds").glob("shard-*.npz"))) == 3
    back = load_shards(tmp_path / "ds")
    for k in shards.DATA_KEYS:
        np.testing.assert_array_equal(back[k], data[k])
    assert shards.dataset_digest(tmp_path / "ds").startswith("sha256:")
    train, val = split_by_world(back, val_fraction=0.25, seed=0)
    assert set(train["world"]).isdisjoint(val["world"])
    assert len(train["y0"]) + len(val["y0"]) == len(data["y0"]) and len(val["y0"]) > 0


def test_load_shards_rejects_bad_data(tmp_path, data):
    with pytest.raises(DatasetError):
        load_shards(tmp_path)
    bad = dict(data)
    del bad["world"]
    with pytest.raises(DatasetError):
        write_shards(bad, tmp_path / "x")
    bad = dict(data, start=data["start"][:, :6])
    with pytest.raises(DatasetError):
        write_shards(bad, tmp_path / "y")


def test_fit_writes_curves_checkpoints_and_resumes_exactly(tmp_path, data):
    train, val = split_by_world(data, val_fraction=0.25, seed=0)
    calls = []

    def validate_fn(gen_fn):
        out = gen_fn(val["y0"][:2], 3, np.random.default_rng(0))
        calls.append(out.shape)
        return {"collision_free": 0.5}

    full = fit(WGANConfig(epochs=2, **TINY), train, val, tmp_path / "a", validate_fn=validate_fn, progress=False)
    assert calls == [(2, 3, K, 7)] * 2
    assert [r["epoch"] for r in full.history] == [1, 2]
    with open(tmp_path / "a" / "losses.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    for col in ("critic_loss", "generator_loss", "gradient_penalty", "wasserstein", "val_l2",
                "val_best_of_n_l2", "val_collision_free"):
        assert col in rows[0]
    assert float(rows[1]["val_best_of_n_l2"]) <= float(rows[1]["val_l2"])
    assert (tmp_path / "a" / "curves.png").stat().st_size > 1000
    assert full.last_checkpoint.name == "checkpoint-0002.pt" and full.best_checkpoint.exists()

    # interrupted after one epoch, then resumed: identical weights to the uninterrupted run
    fit(WGANConfig(epochs=1, **TINY), train, val, tmp_path / "b", progress=False)
    resumed = fit(WGANConfig(epochs=2, **TINY), train, val, tmp_path / "b", progress=False)
    assert resumed.resumed_from == 1 and len(resumed.history) == 2
    for a, b in zip(full.generator.state_dict().values(), resumed.generator.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)

    g, ck = load_generator(full.last_checkpoint)
    y = torch.rand(2, 5, 32, 32)
    torch.testing.assert_close(g(y), full.generator(y))
    assert ck["epoch"] == 2

    with pytest.raises(ResumeMismatch):
        fit(WGANConfig(epochs=3, **dict(TINY, n_critic=3)), train, val, tmp_path / "b", progress=False)


def test_collision_validate_fn_counts_valid_rows(data):
    from trainer.validation import collision_validate_fn

    lim = np.tile([[-1.0, 1.0]], (7, 1))

    class HalfSpace:  # valid iff joint 0 > 0
        def check(self, qs):
            return qs[:, 0] > 0

    fn = collision_validate_fn(data, {w: HalfSpace() for w in np.unique(data["world"])}, lim, n=2)
    always_high = lambda y0, n, rng: np.full((len(y0), n, K, 7), 0.9, np.float32)  # noqa: E731
    always_low = lambda y0, n, rng: np.full((len(y0), n, K, 7), 0.1, np.float32)  # noqa: E731
    high, low = fn(always_high), fn(always_low)
    assert high["collision_free"] == 1.0 and low["collision_free"] == 0.0
    assert 0.4 < high["collision_free_uniform"] < 0.6


def test_warm_start_records_the_zero_step_baseline_and_moves_the_generator(tmp_path, data):
    """pretrain_steps > 0: an epoch-0 row holds the untrained generator's distance and the warm-started one's."""
    train, val = split_by_world(data, 0.25, seed=0)
    cfg = WGANConfig(epochs=0, pretrain_steps=30, pretrain_lr=1e-2, **TINY)
    g0 = Trainer(cfg).generator  # the same seeded initialisation fit starts from
    res = fit(cfg, train, val, tmp_path / "w", progress=False)
    assert len(res.history) == 1 and res.history[0]["epoch"] == 0
    row = res.history[0]
    assert np.isfinite(row["val_l2_zero_step"]) and np.isfinite(row["val_l2"])
    assert row["val_l2"] != row["val_l2_zero_step"]  # 30 L1 steps at a high rate must change the proposals
    # the supervised target is the data: the training L1 went down from the untrained generator's
    y = torch.from_numpy(diffuse_batch(train["y0"][:32], 25, np.random.default_rng(0)))
    real = torch.from_numpy(train["exemplars"][:32])
    with torch.no_grad():
        before = (g0(y) - real).abs().mean().item()
        after = (res.generator(y) - real).abs().mean().item()
    assert after < before


def test_clean_condition_keeps_start_and_goal_exact_in_training_and_on_the_card(data):
    from service.robot import load_robot
    from trainer.export import build_card
    from trainer.wgan import diffuse_batch

    y0 = data["y0"][:4]
    noisy = diffuse_batch(y0, 50, np.random.default_rng(0))
    clean = diffuse_batch(y0, 50, np.random.default_rng(0), clean_condition=True)
    np.testing.assert_array_equal(clean[:, 4], y0[:, 4])
    np.testing.assert_array_equal(clean[:, :4], noisy[:, :4])
    assert np.abs(noisy[:, 4] - y0[:, 4]).max() > 0.1
    robot = load_robot()
    card = build_card("x", "0", robot.joint_names, robot.joint_limits, WGANConfig(clean_condition=True))
    assert card.hyperparameters["clean_condition"] is True
    assert build_card("x", "0", robot.joint_names, robot.joint_limits, WGANConfig()).hyperparameters[
        "clean_condition"] is False
