"""Random network distillation (Burda et al. 2018): the exploration bonus of the RM+RND baseline."""

from __future__ import annotations

import math

import numpy as np


class RND:
    """Random network distillation bonus (Burda et al. 2018), predictor trained online (torch)."""

    def __init__(self, obs_dim: int, hidden: int, features: int, lr: float, seed: int):
        import torch

        self.torch = torch
        g = torch.Generator().manual_seed(seed)

        def mlp():
            net = torch.nn.Sequential(
                torch.nn.Linear(obs_dim, hidden),
                torch.nn.LeakyReLU(),
                torch.nn.Linear(hidden, hidden),
                torch.nn.LeakyReLU(),
                torch.nn.Linear(hidden, features),
            )
            with torch.no_grad():
                for prm in net.parameters():
                    prm.copy_((torch.rand(prm.shape, generator=g) * 2 - 1) / math.sqrt(max(1, prm.shape[-1])))
            return net

        self.target, self.predictor = mlp(), mlp()
        for prm in self.target.parameters():
            prm.requires_grad_(False)
        self.opt = torch.optim.Adam(self.predictor.parameters(), lr=lr)
        self.gen = g
        self.obs_mean = np.zeros(obs_dim)
        self.obs_var = np.ones(obs_dim)
        self.obs_count = 1e-4
        self.r_var, self.r_count = 1.0, 1e-4

    def _norm(self, obs: np.ndarray):
        z = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + 1e-8), -5, 5)
        return self.torch.as_tensor(z, dtype=self.torch.float32)

    def prediction_error(self, obs: np.ndarray) -> np.ndarray:
        """Squared predictor error per observation under the current statistics (no updates)."""
        with self.torch.no_grad():
            x = self._norm(obs)
            return ((self.predictor(x) - self.target(x)) ** 2).mean(-1).numpy().astype(np.float64)

    def bonus(self, next_obs: np.ndarray) -> np.ndarray:
        """Intrinsic reward per transition, divided by its running std; updates the statistics."""
        bm, bv, bc = next_obs.mean(0), next_obs.var(0), next_obs.shape[0]
        tot = self.obs_count + bc
        delta = bm - self.obs_mean
        self.obs_mean = self.obs_mean + delta * bc / tot
        self.obs_var = (self.obs_var * self.obs_count + bv * bc + delta**2 * self.obs_count * bc / tot) / tot
        self.obs_count = tot
        err = self.prediction_error(next_obs)
        n = err.shape[0]
        tot = self.r_count + n
        self.r_var = (self.r_var * self.r_count + err.var() * n + err.mean() ** 2 * self.r_count * n / tot) / tot
        self.r_count = tot
        return err / math.sqrt(self.r_var + 1e-8)

    def train(self, next_obs: np.ndarray, minibatch: int = 256) -> float:
        """One pass of the predictor over the rollout's next observations."""
        x = self._norm(next_obs)
        perm = self.torch.randperm(x.shape[0], generator=self.gen)
        losses = []
        for s in range(0, x.shape[0], minibatch):
            xb = x[perm[s : s + minibatch]]
            loss = ((self.predictor(xb) - self.target(xb)) ** 2).mean()
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            losses.append(float(loss.detach()))
        return float(np.mean(losses))
