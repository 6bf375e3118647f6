"""n MLPs of one shape in one network (weights (n, in, out), one batched matmul a layer), the offline methods'
actors and critics (CPL, IPL). Inputs are normalised by buffers set from the pool; ReLU hidden layers, optional
(inverted) dropout, a linear or tanh output. Parameters of different rows are disjoint, so with an elementwise
optimiser (Adam) training the rows together is training each alone."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
from torch import nn

__all__ = ["BatchedMLP", "MeanPolicy", "dropout_keep"]


def dropout_keep(shape: torch.Size | tuple[int, ...], p: float, g: torch.Generator) -> torch.Tensor:
    """Inverted-dropout multipliers: 0 with probability p (to 1/256: 0.25 is exact), else 1 / (1 - p). The
    bytes of int64 draws, 8 per draw: four times faster here than torch.rand's floats, and dropout was half
    of a CPL fine-tuning update's time with those (docs/decisions.md)."""
    k = round(p * 256)
    n = math.prod(shape)
    raw = torch.randint(-(2**63), 2**63 - 1, ((n + 7) // 8,), generator=g, dtype=torch.int64).view(torch.uint8)
    return (raw[:n].view(shape) >= k).to(torch.float32) * (256 / (256 - k))


class BatchedMLP(nn.Module):
    """Rows f_i(x) = out(MLP_i((x - mean) / std)), i < n; every row starts from the same draw (orthogonal weights,
    zero biases, seeded), so a row's start does not depend on n."""

    in_mean: torch.Tensor
    in_std: torch.Tensor

    def __init__(
        self, n: int, in_dim: int, out_dim: int, hidden: int, n_layers: int, dropout: float = 0.0,
        out: Literal["linear", "tanh"] = "linear", seed: int = 0,
    ) -> None:  # fmt: skip
        super().__init__()
        if min(n, in_dim, out_dim, hidden, n_layers) < 1 or not 0 <= dropout < 1 or out not in ("linear", "tanh"):
            raise ValueError(f"bad BatchedMLP shape: n {n}, in {in_dim}, out {out_dim}, hidden {hidden}x{n_layers}")
        self.n, self.in_dim, self.out_dim, self.hidden, self.n_layers = n, in_dim, out_dim, hidden, n_layers
        self.dropout, self.out, self.seed = float(dropout), out, int(seed)
        sizes = [in_dim] + [hidden] * n_layers + [out_dim]
        g = torch.Generator().manual_seed(int(seed))
        ws, bs = [], []
        for i, o in zip(sizes[:-1], sizes[1:]):  # the CPL and IPL codes' ortho_init: orthogonal, gain 1, zero bias
            w = nn.init.orthogonal_(torch.empty(o, i), generator=g).T.contiguous()
            ws.append(nn.Parameter(w[None].repeat(n, 1, 1)))
            bs.append(nn.Parameter(torch.zeros(n, o)))
        self.weights, self.biases = nn.ParameterList(ws), nn.ParameterList(bs)
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))

    def config(self) -> dict:
        return {
            "n": self.n, "in_dim": self.in_dim, "out_dim": self.out_dim, "hidden": self.hidden,
            "n_layers": self.n_layers, "dropout": self.dropout, "out": self.out, "seed": self.seed,
        }  # fmt: skip

    @classmethod
    def from_config(cls, c: dict) -> BatchedMLP:
        return cls(c["n"], c["in_dim"], c["out_dim"], c["hidden"], c["n_layers"], c["dropout"], c["out"], c["seed"])

    def set_input_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.in_mean.copy_(torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.in_std.copy_(torch.as_tensor(np.where(np.asarray(std) < 1e-6, 1.0, std), dtype=torch.float32))

    def forward(
        self, x: torch.Tensor, generator: torch.Generator | None = None, rows: slice = slice(None)
    ) -> torch.Tensor:
        """x (r, B, in_dim) -> (r, B, out_dim) for the rows ``rows`` (r of them); dropout where ``generator`` is
        given (training)."""
        h = (x - self.in_mean) / self.in_std
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b[rows, None, :], h, w[rows])
            if k < last:
                h = torch.relu(h)
                if generator is not None and self.dropout > 0:
                    h = h * dropout_keep(h.shape, self.dropout, generator)
        return torch.tanh(h) if self.out == "tanh" else h

    def copies(self, n: int, of: int = 0) -> BatchedMLP:
        """n copies of row ``of`` (one start for every user; one user's network alone)."""
        out = BatchedMLP.from_config({**self.config(), "n": n})
        with torch.no_grad():
            for dst, src in zip(list(out.weights) + list(out.biases), list(self.weights) + list(self.biases)):
                dst.copy_(src[of : of + 1].expand_as(dst))
            out.in_mean.copy_(self.in_mean)
            out.in_std.copy_(self.in_std)
        return out


class MeanPolicy:
    """User u's served policy from a batched actor of observations: a = f_u(s), its mean action (CPL's
    deterministic actor; IPL's Gaussian served at its mean, as its code evaluates), with the
    ``act(obs, rng, deterministic)`` of the PPO policies, so evaluation and probes read it."""

    def __init__(self, actors: BatchedMLP, user: int) -> None:
        if not 0 <= user < actors.n:
            raise ValueError(f"user {user} is not among the {actors.n} actors")
        self.actor = actors.copies(1, user)

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None, deterministic: bool = True) -> np.ndarray:
        o = torch.from_numpy(np.asarray(obs, np.float32).reshape(1, -1, self.actor.in_dim))
        with torch.no_grad():
            a = self.actor(o)[0].numpy().astype(np.float64)
        return np.clip(a, -1.0, 1.0).reshape(*np.shape(obs)[:-1], -1)
