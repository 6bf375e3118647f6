"""A small client of the curripo service for a robot: its user's served policy, run locally.

    from curripo_client import Client
    policy = Client("http://127.0.0.1:8000", token, user_id).policy()
    action = policy.act(observation)          # (obs_dim,) or (n, obs_dim) -> (act_dim,) or (n, act_dim)
    sample = policy.act(observation, rng, deterministic=False)   # the stochastic policy, noise from rng

``policy()`` downloads the checkpoint the service serves this user (Eq. serve) once, as ONNX run by onnxruntime
when it is installed (``GET /checkpoints/{id}/onnx``), else as its weights run with numpy
(``GET /checkpoints/{id}/weights``, curripo_core.policy.ServedPolicy); both give ``POST /users/{id}/act``'s
deterministic actions (to 1e-5), and with an rng the same samples of the stochastic policy (its mean plus its
std times the rng's normal draws), as the experiments evaluate it. Every ``refresh_s`` seconds of use, ``act``
asks the service which checkpoint it serves now and downloads it when it changed; ``refresh()`` does so at once.
Only the standard library, numpy and curripo_core.policy (numpy only) are needed to run it, and onnxruntime if
present; nothing here blocks except the HTTP calls themselves."""

from __future__ import annotations

import json
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from curripo_core.policy import box_action  # numpy only: the action rule of every curripo policy

__all__ = ["Client", "LocalPolicy", "ServiceError"]

Backend = Literal["auto", "onnx", "numpy"]


class ServiceError(RuntimeError):
    """The service answered with an error status: ``status`` and its ``detail``."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"{status}: {detail}")
        self.status, self.detail = status, detail


class _Runner(Protocol):
    def __call__(self, obs: np.ndarray) -> np.ndarray: ...  # the Gaussian's float32 mean, before the box


@dataclass(frozen=True)
class Client:
    """The service at ``url`` as user ``user_id`` with its bearer ``token``."""

    url: str
    token: str
    user_id: int
    timeout: float = 30.0

    def _get(self, path: str) -> bytes:
        req = urllib.request.Request(self.url.rstrip("/") + path, headers={"Authorization": f"Bearer {self.token}"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return r.read()
        except urllib.error.HTTPError as e:
            body = e.read()
            try:
                detail = json.loads(body)["detail"]
            except (ValueError, KeyError, TypeError):
                detail = body.decode(errors="replace")
            raise ServiceError(e.code, str(detail)) from None

    def served(self) -> dict:
        """``GET /users/{id}/policy``: the served checkpoint's id, competence, traversal, obs_dim, act_dim."""
        return json.loads(self._get(f"/users/{self.user_id}/policy"))

    def policy(self, backend: Backend = "auto", refresh_s: float = 60.0) -> LocalPolicy:
        """The user's served policy, downloaded and ready to run locally (see the module docstring)."""
        if backend not in ("auto", "onnx", "numpy"):
            raise ValueError(f"backend must be auto, onnx or numpy, got {backend!r}")
        if not (refresh_s >= 0):
            raise ValueError(f"refresh_s must be >= 0, got {refresh_s!r}")
        return LocalPolicy(self, backend, refresh_s)


class LocalPolicy:
    """A served checkpoint on this machine; ``act`` runs it, refreshing now and then (``refresh_s``)."""

    def __init__(self, client: Client, backend: Backend, refresh_s: float) -> None:
        self.client, self.refresh_s = client, refresh_s
        if backend == "auto":
            try:
                import onnxruntime  # noqa: F401
            except ImportError:
                backend = "numpy"
            else:
                backend = "onnx"
        self.backend: Literal["onnx", "numpy"] = backend
        self.checkpoint_id = -1
        self.obs_dim = self.act_dim = 0
        self.served: dict = {}
        """what ``GET /users/{id}/policy`` said at the last refresh (how, competence, traversal_id, ...)."""
        self.std = np.zeros(0, np.float32)
        self._run: _Runner | None = None
        self._checked = 0.0
        self.refresh()

    def refresh(self) -> bool:
        """Ask which checkpoint the service serves the user now; download it if it is another. True if it was."""
        pol = self.client.served()
        self._checked = time.monotonic()
        self.served = pol
        if pol["checkpoint_id"] == self.checkpoint_id and self._run is not None:
            return False
        ck = int(pol["checkpoint_id"])
        self._run, self.std = self._load(ck, int(pol["obs_dim"]))
        self.checkpoint_id, self.obs_dim, self.act_dim = ck, int(pol["obs_dim"]), int(pol["act_dim"])
        return True

    def _load(self, ck: int, obs_dim: int) -> tuple[_Runner, np.ndarray]:
        if self.backend == "onnx":
            import onnxruntime as ort

            session = ort.InferenceSession(
                self.client._get(f"/checkpoints/{ck}/onnx"), providers=["CPUExecutionProvider"]
            )
            std = session.run(["std"], {"observation": np.zeros((1, obs_dim))})[0]
            return (lambda obs: session.run(["mean"], {"observation": obs})[0]), np.asarray(std, np.float32)
        from curripo_core.policy import ServedPolicy, load_checkpoint

        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "checkpoint.safetensors"
            path.write_bytes(self.client._get(f"/checkpoints/{ck}/weights"))
            served = ServedPolicy(load_checkpoint(path)[0])
        return served.mean, served.std

    def act(self, obs, rng: np.random.Generator | None = None, deterministic: bool = True) -> np.ndarray:
        """Action(s) for raw observation(s): (obs_dim,) -> (act_dim,), (n, obs_dim) -> (n, act_dim). Deterministic
        (the mean, as ``/act`` answers) unless ``deterministic=False``: then mean + std * ``rng``'s normal draws
        (float64 rounded to float32, as the experiments' policies draw them); both in the [-1, 1] box."""
        if not deterministic and rng is None:
            raise ValueError("a stochastic action needs an rng (or deterministic=True)")  # before any download
        if self.refresh_s and time.monotonic() - self._checked >= self.refresh_s:
            self.refresh()
        x = np.asarray(obs, dtype=np.float64)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != self.obs_dim or not np.isfinite(x).all():
            raise ValueError(
                f"observations must be finite, of shape ({self.obs_dim},) or (n, {self.obs_dim}); got {np.shape(obs)}"
            )
        assert self._run is not None
        a = box_action(np.array(self._run(np.ascontiguousarray(x)), dtype=np.float32), self.std, rng, deterministic)
        return a[0] if single else a
