"""The WGAN-GP training loop (paper, Sec. Methodology / Experiments): config, steps, checkpoints, ``fit``.

The networks are in ``trainer.models``, the dataset shards in
``trainer.shards``, the validation metrics in ``trainer.validation`` and the
plots in ``trainer.plots``.

Training (Gulrajani et al. 2017, the paper's settings): lambda = 10, n_critic
= 5, batch 128, Adam(betas=(0.5, 0.9)), learning rate 4e-5 (:data:`PAPER_LR`)
for both networks: ``WGANConfig.paper()``. During training each sample gets
its own diffusion step t ~ U{1..encoding.DIFFUSION_T_MAX}; inference uses the
fixed ``inference_t`` that goes into the model card.

Defaults that differ from the paper, chosen so that training is practical on
two CPU cores (a few thousand critic steps instead of ~1e5), each switchable:
- learning rates :data:`DEFAULT_LR` (generator) and :data:`DEFAULT_LR_CRITIC`
  (critic), a two time-scale update (Heusel et al. 2017). With one rate of
  2e-4 for both, the generator outran the critic within ~15 generator steps
  (outputs saturated, Wasserstein estimate negative); with TTUR it stayed stable.
- an auxiliary supervised L1 term to the ground-truth matrix in the generator
  loss (``aux_l1_weight``, mean absolute error over the K x 7 entries; at 1.0
  its gradient is ~1/10 of the adversarial one, as the critic's slope is ~1
  over the 112 entries). Set 0 for the pure adversarial objective.
- the generator's straight-line prior (``line_prior``, see
  :class:`ExemplarGenerator`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Final

import numpy as np
import torch
from torch import nn

from service import encoding

from .models import Critic, ExemplarGenerator
from .plots import plot_history, write_history_csv
from .shards import DatasetError, check_data
from .validation import GeneratorCallable, make_callable, validation_metrics

PAPER_LR: Final = 4e-5
DEFAULT_LR: Final = 1e-4
DEFAULT_LR_CRITIC: Final = 4e-4
CHECKPOINT_RE: Final = re.compile(r"^checkpoint-(\d{4,})\.pt$")


class ResumeMismatch(ValueError):
    """out_dir holds checkpoints of a run with a different configuration."""


def interpolate(real: torch.Tensor, fake: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """x_hat = alpha * real + (1 - alpha) * fake, alpha (N,) in [0, 1] per sample."""
    a = alpha.reshape(-1, *([1] * (real.dim() - 1)))
    return a * real + (1.0 - a) * fake


def gradient_penalty(
    critic: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    cond: torch.Tensor,
    real: torch.Tensor,
    fake: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """E[(||grad_x D(cond, x_hat)||_2 - 1)^2] on random interpolates x_hat between real and fake.

    cond: (N, 5, 32, 32); real, fake: (N, K, 7). The gradient is taken w.r.t. the
    matrix only (the condition is given). Returns a scalar (not yet times lambda).
    """
    alpha = torch.rand(real.shape[0], generator=generator, dtype=real.dtype)
    x_hat = interpolate(real.detach(), fake.detach(), alpha).requires_grad_(True)
    score = critic(cond, x_hat)
    (grad,) = torch.autograd.grad(score.sum(), x_hat, create_graph=True)
    norm = grad.reshape(grad.shape[0], -1).norm(2, dim=1)
    return ((norm - 1.0) ** 2).mean()


@dataclass
class WGANConfig:
    """Training settings (see the module docstring for where the defaults leave the paper).

    lr: generator learning rate; lr_critic: the critic's (None = lr).
    aux_l1_weight: weight of the supervised L1 term (0 = pure WGAN-GP).
    t_min, t_max: training diffusion steps are drawn uniformly from [t_min, t_max];
    inference_t: the fixed step written into the model card.
    critic_condition: the critic sees the clean y0 ("y0") or the generator's y_t.
    val_proposals: proposals per validation sample (for best-of-n).
    """

    epochs: int = 50
    batch_size: int = 128
    lr: float = DEFAULT_LR
    lr_critic: float | None = DEFAULT_LR_CRITIC
    betas: tuple[float, float] = (0.5, 0.9)
    n_critic: int = 5
    critic_warmup: int = 0  # extra critic-only steps before the first generator step
    gp_lambda: float = 10.0
    aux_l1_weight: float = 1.0
    t_min: int = 1
    t_max: int = encoding.DIFFUSION_T_MAX
    inference_t: int = 25
    k: int = encoding.EXEMPLAR_ROWS
    width: int = 32
    hidden: int = 256
    line_prior: bool = True
    critic_condition: str = "y0"  # "y0" (clean image) or "y_t" (the generator's own input)
    seed: int = 0
    val_proposals: int = 8
    val_max_samples: int = 512
    keep_checkpoints: int = 3
    threads: int | None = None
    # Supervised warm start (beyond the paper): L1 regression of the generator alone
    # before the adversarial epochs. Generator updates are 1/n_critic of all steps,
    # so on two CPU cores the adversarial loop alone moves the generator very little.
    pretrain_steps: int = 0  # ganplan-train fit uses 1000
    pretrain_lr: float = 1e-3
    # Beyond the paper: diffuse the image channels only, the condition channel (start, goal) stays
    # exact (encoding.diffuse(clean_condition=True)); the card's hyper-parameters tell the service.
    clean_condition: bool = False

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        if self.critic_condition not in ("y0", "y_t"):
            raise ValueError("critic_condition must be 'y0' or 'y_t'")
        if not 1 <= self.t_min <= self.t_max <= encoding.DIFFUSION_STEPS:
            raise ValueError("need 1 <= t_min <= t_max <= DIFFUSION_STEPS")
        if not 1 <= self.inference_t <= encoding.DIFFUSION_STEPS:
            raise ValueError("inference_t outside the diffusion schedule")
        if self.batch_size < 1 or self.n_critic < 1 or self.epochs < 0:
            raise ValueError("batch_size, n_critic must be >= 1 and epochs >= 0")

    @classmethod
    def paper(cls, **overrides: Any) -> "WGANConfig":
        """The paper's settings: one learning rate 4e-5, no auxiliary term, no line prior."""
        base = dict(lr=PAPER_LR, lr_critic=None, aux_l1_weight=0.0, line_prior=False, pretrain_steps=0)
        return cls(**{**base, **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "WGANConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# Config fields that may change between a run and its resumption.
_RESUMABLE_CHANGES: Final = {"epochs", "val_max_samples", "keep_checkpoints", "threads"}


def make_models(config: WGANConfig) -> tuple[ExemplarGenerator, Critic]:
    torch.manual_seed(config.seed)
    return (ExemplarGenerator(config.k, config.width, config.hidden, config.line_prior),
            Critic(config.k, config.width, config.hidden))


def make_optimizers(g: nn.Module, d: nn.Module, config: WGANConfig) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    lr_d = config.lr if config.lr_critic is None else config.lr_critic
    return (torch.optim.Adam(g.parameters(), lr=config.lr, betas=config.betas),
            torch.optim.Adam(d.parameters(), lr=lr_d, betas=config.betas))


def diffuse_batch(y0: np.ndarray, t: np.ndarray | int, rng: np.random.Generator,
                  clean_condition: bool = False) -> np.ndarray:
    """y_t for a batch through ``encoding.diffuse`` (the serving code path). y0: (N, 5, 32, 32); t: (N,) or int."""
    t = np.broadcast_to(np.asarray(t), (y0.shape[0],))
    b = encoding.beta_hat(t).reshape(-1, 1, 1, 1)
    eps = rng.standard_normal(y0.shape, dtype=np.float32)
    return encoding.diffuse(y0, b, eps, clean_condition=clean_condition)


class Trainer:
    """One WGAN-GP run: models, optimisers and the update steps (no I/O)."""

    def __init__(self, config: WGANConfig) -> None:
        self.config = config
        self.generator, self.critic = make_models(config)
        self.opt_g, self.opt_d = make_optimizers(self.generator, self.critic, config)
        self.step = 0  # critic steps taken

    def _batch(self, y0: np.ndarray, rng: np.random.Generator):
        c = self.config
        t = rng.integers(c.t_min, c.t_max + 1, size=y0.shape[0])
        y_t = torch.from_numpy(diffuse_batch(y0, t, rng, c.clean_condition))
        cond = torch.from_numpy(np.ascontiguousarray(y0)) if c.critic_condition == "y0" else y_t
        return y_t, cond

    def train_step(self, y0: np.ndarray, real: np.ndarray, rng: np.random.Generator,
                   torch_gen: torch.Generator) -> dict[str, float]:
        """One critic update, and a generator update every ``n_critic``-th call.

        y0: (N, 5, 32, 32); real: (N, K, 7) ground-truth matrices. Returns the losses.
        """
        c = self.config
        g, d = self.generator, self.critic
        real_t = torch.from_numpy(np.ascontiguousarray(real, dtype=np.float32))
        y_t, cond = self._batch(y0, rng)
        with torch.no_grad():
            fake = g(y_t)
        d_real, d_fake = d(cond, real_t).mean(), d(cond, fake).mean()
        gp = gradient_penalty(d, cond, real_t, fake, generator=torch_gen)
        loss_d = d_fake - d_real + c.gp_lambda * gp
        self.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        self.opt_d.step()
        self.step += 1
        out = {"critic_loss": loss_d.item(), "gradient_penalty": gp.item(), "wasserstein": (d_real - d_fake).item()}
        if self.step > c.critic_warmup and (self.step - c.critic_warmup) % c.n_critic == 0:
            y_t, cond = self._batch(y0, rng)
            fake = g(y_t)
            adv = -d(cond, fake).mean()
            aux = (fake - real_t).abs().mean()
            loss_g = adv + c.aux_l1_weight * aux
            self.opt_g.zero_grad(set_to_none=True)
            loss_g.backward()
            self.opt_g.step()
            out.update(generator_loss=loss_g.item(), aux_l1=aux.item())
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.state_dict(), "critic": self.critic.state_dict(),
                "opt_g": self.opt_g.state_dict(), "opt_d": self.opt_d.state_dict(), "step": self.step}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.generator.load_state_dict(s["generator"])
        self.critic.load_state_dict(s["critic"])
        self.opt_g.load_state_dict(s["opt_g"])
        self.opt_d.load_state_dict(s["opt_d"])
        self.step = int(s["step"])


@dataclass
class FitResult:
    generator: ExemplarGenerator
    history: list[dict[str, float]]
    out_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    best_epoch: int | None
    resumed_from: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def _checkpoints(out_dir: Path) -> list[tuple[int, Path]]:
    found = [(int(m.group(1)), p) for p in out_dir.glob("checkpoint-*.pt") if (m := CHECKPOINT_RE.match(p.name))]
    return sorted(found)


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=False)


def load_generator(path: str | os.PathLike) -> tuple[ExemplarGenerator, dict[str, Any]]:
    """The generator of a checkpoint (eval mode) and the checkpoint dict (config, history, ...)."""
    ck = load_checkpoint(path)
    g = ExemplarGenerator(**ck["generator_hparams"])
    g.load_state_dict(ck["trainer"]["generator"])
    return g.eval(), ck


def _validate(g: nn.Module, config: WGANConfig, val_data: dict[str, np.ndarray], validate_fn) -> dict[str, float]:
    """Validation metrics at the inference diffusion step, plus ``validate_fn``'s (keys prefixed ``val_``)."""
    gen_fn = make_callable(g, config.inference_t, clean_condition=config.clean_condition)
    row = validation_metrics(gen_fn, val_data, config.val_proposals, np.random.default_rng([config.seed, 7919]),
                             config.val_max_samples)
    if validate_fn is not None:
        for k, v in validate_fn(gen_fn).items():
            row[k if k.startswith("val_") else f"val_{k}"] = float(v)
    g.train()
    return row


def pretrain_supervised(generator: nn.Module, train_data: dict[str, np.ndarray], config: WGANConfig,
                        progress: bool = False) -> float:
    """L1 regression of the generator on (y_t, ground-truth matrix) with random diffusion steps.

    Returns the mean L1 of the last 100 steps. Seeded from config.seed.
    """
    from tqdm.auto import tqdm

    rng = np.random.default_rng([config.seed, 424242])
    torch.manual_seed(config.seed)
    opt = torch.optim.Adam(generator.parameters(), lr=config.pretrain_lr)
    n = len(train_data["y0"])
    bs = min(config.batch_size, n)
    recent: list[float] = []
    generator.train()
    for _ in tqdm(range(config.pretrain_steps), desc="warm start", disable=not progress, leave=False):
        idx = rng.integers(0, n, bs)
        t = rng.integers(config.t_min, config.t_max + 1, bs)
        y_t = torch.from_numpy(diffuse_batch(train_data["y0"][idx], t, rng, config.clean_condition))
        real = torch.from_numpy(np.asarray(train_data["exemplars"][idx], np.float32))
        loss = (generator(y_t) - real).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        recent = (recent + [float(loss.item())])[-100:]
    return float(np.mean(recent)) if recent else math.nan


def fit(
    config: WGANConfig,
    train_data: dict[str, np.ndarray],
    val_data: dict[str, np.ndarray],
    out_dir: str | os.PathLike,
    validate_fn: Callable[[GeneratorCallable], dict[str, float]] | None = None,
    progress: bool = True,
) -> FitResult:
    """Train for ``config.epochs`` epochs, resuming from the last checkpoint in out_dir.

    Each epoch: shuffled batches, one critic step per batch and a generator
    step every n_critic batches; then validation (:func:`validation_metrics`
    at ``config.inference_t`` plus ``validate_fn(generator_callable)``, whose
    dict keys are prefixed ``val_`` if they are not already), a checkpoint
    ``checkpoint-NNNN.pt`` (the last ``keep_checkpoints`` are kept, plus
    ``best.pt`` by lowest val_l2), ``losses.csv`` and ``curves.png``.
    Randomness is seeded from (seed, epoch), so a resumed run equals an
    uninterrupted one.
    """
    from tqdm.auto import tqdm

    n_train = check_data(train_data)
    check_data(val_data)
    if train_data["exemplars"].shape[1] != config.k:
        raise DatasetError(f"dataset K={train_data['exemplars'].shape[1]} but config.k={config.k}")
    if config.threads:
        torch.set_num_threads(int(config.threads))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(config)
    history: list[dict[str, float]] = []
    best = (math.inf, None)
    start_epoch = 0
    ckpts = _checkpoints(out)
    if ckpts:
        ck = load_checkpoint(ckpts[-1][1])
        old = {k: v for k, v in ck["config"].items() if k not in _RESUMABLE_CHANGES}
        new = {k: v for k, v in config.to_dict().items() if k not in _RESUMABLE_CHANGES}
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ResumeMismatch(f"{out.name} holds a run with other settings ({diff}); use another out_dir")
        trainer.load_state_dict(ck["trainer"])
        history = ck["history"]
        start_epoch = int(ck["epoch"])
        best = (ck.get("best_val_l2", math.inf), ck.get("best_epoch"))
    g = trainer.generator
    if not ckpts and config.pretrain_steps > 0:
        zero = _validate(g, config, val_data, None)
        t0 = time.perf_counter()
        l1 = pretrain_supervised(g, train_data, config, progress)
        row0: dict[str, float] = {"epoch": 0, "steps": 0, "aux_l1": l1, "train_s": time.perf_counter() - t0,
                                  "val_l2_zero_step": zero["val_l2"]}
        row0.update(_validate(g, config, val_data, validate_fn))
        history.append(row0)
        if progress:
            tqdm.write("warm start: " + ", ".join(f"{k}={v:.4g}" for k, v in row0.items() if k != "epoch"))
    batches = max(1, n_train // config.batch_size)  # drop the ragged last batch (fixed batch statistics)
    bs = min(config.batch_size, n_train)
    for epoch in range(start_epoch + 1, config.epochs + 1):
        rng = np.random.default_rng([config.seed, epoch])
        torch_gen = torch.Generator().manual_seed(config.seed * 100003 + epoch)
        perm = rng.permutation(n_train)
        t0 = time.perf_counter()
        sums: dict[str, list[float]] = {}
        bar = tqdm(range(batches), desc=f"epoch {epoch}/{config.epochs}", disable=not progress, leave=False)
        g.train()
        for b in bar:
            idx = np.sort(perm[b * bs:(b + 1) * bs])
            losses = trainer.train_step(train_data["y0"][idx], train_data["exemplars"][idx], rng, torch_gen)
            for k, v in losses.items():
                sums.setdefault(k, []).append(v)
            bar.set_postfix(d=f"{losses['critic_loss']:.3f}", w=f"{losses['wasserstein']:.3f}")
        row: dict[str, float] = {"epoch": epoch, "steps": trainer.step}
        for k in ("critic_loss", "generator_loss", "gradient_penalty", "wasserstein", "aux_l1"):
            row[k] = float(np.mean(sums[k])) if k in sums else math.nan
        row["train_s"] = time.perf_counter() - t0
        row.update(_validate(g, config, val_data, validate_fn))
        history.append(row)
        if row["val_l2"] < best[0]:
            best = (row["val_l2"], epoch)
        state = {"epoch": epoch, "config": config.to_dict(), "trainer": trainer.state_dict(),
                 "generator_hparams": g.hparams, "history": history, "best_val_l2": best[0], "best_epoch": best[1]}
        path = out / f"checkpoint-{epoch:04d}.pt"
        _atomic_save(state, path)
        if best[1] == epoch:
            _atomic_save(state, out / "best.pt")
        for _, old_path in _checkpoints(out)[: -max(1, config.keep_checkpoints)]:
            old_path.unlink(missing_ok=True)
        write_history_csv(history, out / "losses.csv")
        plot_history(history, out / "curves.png")
        if progress:
            tqdm.write(f"epoch {epoch}: " + ", ".join(f"{k}={v:.4g}" for k, v in row.items() if k != "epoch"))
    ckpts = _checkpoints(out)
    return FitResult(
        generator=g.eval(),
        history=history,
        out_dir=out,
        last_checkpoint=ckpts[-1][1] if ckpts else None,
        best_checkpoint=(out / "best.pt") if (out / "best.pt").exists() else None,
        best_epoch=best[1],
        resumed_from=start_epoch,
    )
