"""The generator and the critic (paper, Sec. Methodology).

The generator maps the forward-diffused RGB-D+ image y_t (N, 5, 32, 32) to an
exemplar matrix (N, K, 7) in [0, 1]; the randomness of a proposal is the eps of
the diffusion step, so the ONNX graph has the single input y_t. The critic is
conditional: it scores (y0, matrix) pairs.
"""

from __future__ import annotations

import torch
from torch import nn

from service import encoding

def _condition(y: torch.Tensor) -> torch.Tensor:
    """The 14 condition cells of channel 4 (start then goal, scaled): (N, 14)."""
    return y[:, 4].reshape(y.shape[0], -1)[:, : encoding.CONDITION_LENGTH]


class _ImageEncoder(nn.Module):
    """(N, 5, 32, 32) -> (N, out) with three stride-2 convolutions (32 -> 16 -> 8 -> 4)."""

    def __init__(self, width: int, out: int) -> None:
        super().__init__()
        w = width
        self.net = nn.Sequential(
            nn.Conv2d(encoding.CHANNELS, w, 4, 2, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(w, 2 * w, 4, 2, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(2 * w, 4 * w, 4, 2, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(4 * w, 2 * w, 1), nn.LeakyReLU(0.2),
            nn.Flatten(),
            nn.Linear(2 * w * 16, out), nn.LeakyReLU(0.2),
        )

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return self.net(y)


class ExemplarGenerator(nn.Module):
    """f_omega: y_t (N, 5, 32, 32) -> exemplar matrix (N, K, 7) in [0, 1] (sigmoid).

    Convolutions read the image; the 14 condition cells of channel 4 also go
    straight into an MLP (and a linear skip to the output logits), so the
    start/goal need not be dug out of a convolution. Both come from y_t, so
    the model's only input is y_t.

    With ``line_prior`` (default) the output is a residual around the straight
    joint-space line from start to goal read from those cells: row k is
    sigmoid(logit((1 - s_k) start + s_k goal) + delta_k), s_k = k / (K - 1),
    and the last layers start at zero, so an untrained generator proposes the
    straight line (perturbed by the diffusion noise on the condition) and
    training only has to learn the detours. This is not in the paper; it makes
    training on two CPU cores practical.
    """

    def __init__(self, k: int = encoding.EXEMPLAR_ROWS, width: int = 32, hidden: int = 256,
                 line_prior: bool = True) -> None:
        super().__init__()
        self.k = int(k)
        self.line_prior = bool(line_prior)
        self.hparams = {"k": int(k), "width": int(width), "hidden": int(hidden), "line_prior": self.line_prior}
        out = self.k * encoding.N_JOINTS
        self.image = _ImageEncoder(width, 192)
        self.cond = nn.Sequential(nn.Linear(encoding.CONDITION_LENGTH, 128), nn.LeakyReLU(0.2),
                                  nn.Linear(128, 128), nn.LeakyReLU(0.2))
        self.head = nn.Sequential(nn.Linear(192 + 128, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, out))
        self.skip = nn.Linear(encoding.CONDITION_LENGTH, out)
        s = torch.linspace(0.0, 1.0, self.k).reshape(1, self.k, 1) if self.k > 1 else torch.zeros(1, 1, 1)
        self.register_buffer("s", s, persistent=False)
        if self.line_prior:
            for layer in (self.head[-1], self.skip):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def forward(self, y_t: torch.Tensor) -> torch.Tensor:
        c = _condition(y_t)
        h = torch.cat([self.image(y_t), self.cond(c)], dim=1)
        logits = (self.head(h) + self.skip(c)).reshape(-1, self.k, encoding.N_JOINTS)
        if self.line_prior:
            start = c[:, None, : encoding.N_JOINTS]
            goal = c[:, None, encoding.N_JOINTS:]
            line = ((1.0 - self.s) * start + self.s * goal).clamp(1e-3, 1.0 - 1e-3)
            logits = logits + torch.log(line) - torch.log1p(-line)
        return torch.sigmoid(logits)


class Critic(nn.Module):
    """Conditional critic D(y, x): image (N, 5, 32, 32) and matrix (N, K, 7) -> (N,) score.

    No normalisation layers (the gradient penalty is per sample).
    """

    def __init__(self, k: int = encoding.EXEMPLAR_ROWS, width: int = 32, hidden: int = 256) -> None:
        super().__init__()
        self.k = int(k)
        self.hparams = {"k": int(k), "width": int(width), "hidden": int(hidden)}
        m = self.k * encoding.N_JOINTS
        self.image = _ImageEncoder(width, 192)
        self.cond = nn.Sequential(nn.Linear(encoding.CONDITION_LENGTH, 128), nn.LeakyReLU(0.2))
        self.matrix = nn.Sequential(nn.Linear(m, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, hidden), nn.LeakyReLU(0.2))
        self.head = nn.Sequential(nn.Linear(192 + 128 + hidden, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, 1))

    def forward(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = torch.cat([self.image(y), self.cond(_condition(y)), self.matrix(x.reshape(x.shape[0], -1))], dim=1)
        return self.head(h).squeeze(1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
