"""MLP value baseline (mjrl style): V(s, t) from clipped observations plus time features.

Features are ``clip(obs, -10, 10) / 10`` followed by ``(t / 1000)^k`` for k = 1..4, where t is
the step index inside the episode: the time features let the baseline model a finite-horizon
value that falls towards the time limit.  Network (32, 32) ReLU (HERD table 5), Adam with
lr 1e-3 and L2 weight decay 1e-3, 2 epochs of minibatch 64 per fit.

Unlike mjrl, every fit visits all samples (the last, partial minibatch is kept), the shuffling
comes from the ``seed`` passed to :meth:`MLPBaseline.fit` (no global RNG), and the state —
Adam's moments included, since the optimiser persists across fits as in mjrl — exports to a
dict of plain numpy arrays for ``np.savez`` / ``np.load(allow_pickle=False)``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

FORMAT = "herd-mlp-baseline-v1"
_DTYPE = torch.float64
N_TIME_FEATURES = 4


@dataclass(frozen=True)
class BaselineConfig:
    hidden_sizes: tuple[int, ...] = (32, 32)
    lr: float = 1e-3
    weight_decay: float = 1e-3
    epochs: int = 2
    batch_size: int = 64


def baseline_features(obs: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """(N, obs_dim + 4) features; ``t`` defaults to 0..N-1 (one path from its start)."""
    o = np.asarray(obs, dtype=np.float64)
    if o.ndim != 2:
        raise ValueError(f"observations must be (N, obs_dim), got shape {o.shape}")
    steps = np.arange(o.shape[0], dtype=np.float64) if t is None else np.asarray(t, np.float64)
    if steps.shape != (o.shape[0],):
        raise ValueError(f"t must have shape ({o.shape[0]},), got {steps.shape}")
    if not (np.isfinite(o).all() and np.isfinite(steps).all()):
        raise ValueError("observations and t must be finite")
    tt = (steps / 1000.0)[:, None]
    time = np.hstack([tt ** k for k in range(1, N_TIME_FEATURES + 1)])
    return np.hstack([np.clip(o, -10.0, 10.0) / 10.0, time])


class MLPBaseline:
    """Value function fitted by regression on (discounted, possibly bootstrapped) returns."""

    def __init__(self, obs_dim: int, config: BaselineConfig | None = None, seed: int = 0) -> None:
        if obs_dim < 1:
            raise ValueError(f"obs_dim must be >= 1, got {obs_dim}")
        self.obs_dim = int(obs_dim)
        self.config = config or BaselineConfig()
        # torch-style uniform(-1/sqrt(fan_in), +) init from our own generator: reproducible
        # without touching torch's global RNG.
        rng = np.random.default_rng(seed)
        sizes = (self.obs_dim + N_TIME_FEATURES, *self.config.hidden_sizes, 1)
        layers: list[nn.Module] = []
        for i in range(len(sizes) - 1):
            lin = nn.Linear(sizes[i], sizes[i + 1], dtype=_DTYPE)
            bound = 1.0 / np.sqrt(sizes[i])
            with torch.no_grad():
                lin.weight.copy_(torch.as_tensor(
                    rng.uniform(-bound, bound, size=(sizes[i + 1], sizes[i]))))
                lin.bias.copy_(torch.as_tensor(rng.uniform(-bound, bound, size=sizes[i + 1])))
            layers.append(lin)
            if i < len(sizes) - 2:
                layers.append(nn.ReLU())
        self.model = nn.Sequential(*layers)
        self.optimizer = self._make_optimizer()

    def _make_optimizer(self) -> torch.optim.Adam:
        return torch.optim.Adam(self.model.parameters(), lr=self.config.lr,
                                weight_decay=self.config.weight_decay)

    def _linears(self) -> list[nn.Linear]:
        return [m for m in self.model if isinstance(m, nn.Linear)]

    # -- use -----------------------------------------------------------------------------
    def predict(self, obs: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
        """V for each row of ``obs`` at step indices ``t`` (default 0..N-1), shape (N,)."""
        feats = torch.as_tensor(self._features(obs, t))
        with torch.no_grad():
            return self.model(feats).reshape(-1).numpy().copy()

    def fit(self, obs: np.ndarray, t: np.ndarray | None, returns: np.ndarray,
            seed: int) -> dict[str, float]:
        """``epochs`` passes of shuffled minibatch Adam on the MSE; returns the MSE before/after."""
        feats = torch.as_tensor(self._features(obs, t))
        target = torch.as_tensor(np.asarray(returns, dtype=np.float64))
        if target.shape != (feats.shape[0],):
            raise ValueError(f"returns must have shape ({feats.shape[0]},), got {tuple(target.shape)}")
        if not torch.isfinite(target).all():
            raise ValueError("returns contain NaN or inf")
        n = feats.shape[0]
        mse_before = self._mse(feats, target)
        rng = np.random.default_rng(seed)
        bs = self.config.batch_size
        for _ in range(self.config.epochs):
            order = torch.as_tensor(rng.permutation(n))
            for start in range(0, n, bs):
                idx = order[start:start + bs]
                self.optimizer.zero_grad(set_to_none=True)
                loss = torch.mean((self.model(feats[idx]).reshape(-1) - target[idx]) ** 2)
                loss.backward()
                self.optimizer.step()
        return {"mse_before": mse_before, "mse_after": self._mse(feats, target), "samples": n}

    def _features(self, obs: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        feats = baseline_features(obs, t)
        if feats.shape[1] != self.obs_dim + N_TIME_FEATURES:
            raise ValueError(f"baseline expects observations of size {self.obs_dim}, "
                             f"got {feats.shape[1] - N_TIME_FEATURES}")
        return feats

    def _mse(self, feats: torch.Tensor, target: torch.Tensor) -> float:
        if feats.shape[0] == 0:
            return 0.0
        with torch.no_grad():
            return float(torch.mean((self.model(feats).reshape(-1) - target) ** 2))

    # -- checkpoints: plain numpy -------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Weights, biases and Adam state as numpy arrays (``np.savez``-able, no pickle)."""
        header = dict(format=FORMAT, obs_dim=self.obs_dim, config=asdict(self.config))
        out: dict[str, np.ndarray] = {
            "header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8).copy()}
        for i, lin in enumerate(self._linears()):
            out[f"w{i}"] = lin.weight.detach().numpy().copy()
            out[f"b{i}"] = lin.bias.detach().numpy().copy()
        state = self.optimizer.state_dict()["state"]
        for i in range(len(list(self.model.parameters()))):
            s = state.get(i)
            if s is None:  # never stepped
                continue
            out[f"adam_step{i}"] = np.asarray(float(s["step"]), dtype=np.float64)
            out[f"adam_m{i}"] = s["exp_avg"].detach().numpy().copy()
            out[f"adam_v{i}"] = s["exp_avg_sq"].detach().numpy().copy()
        return out

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray]) -> MLPBaseline:
        try:
            header = json.loads(bytes(np.asarray(state["header"], dtype=np.uint8)).decode())
            if header.get("format") != FORMAT:
                raise ValueError(f"not a herd baseline state (format {header.get('format')!r})")
            cfg = dict(header["config"])
            cfg["hidden_sizes"] = tuple(int(h) for h in cfg["hidden_sizes"])
            base = cls(int(header["obs_dim"]), BaselineConfig(**cfg))
            with torch.no_grad():
                for i, lin in enumerate(base._linears()):
                    w, b = np.asarray(state[f"w{i}"]), np.asarray(state[f"b{i}"])
                    if w.shape != tuple(lin.weight.shape) or b.shape != tuple(lin.bias.shape):
                        raise ValueError(f"layer {i} has shape {w.shape}/{b.shape}, expected "
                                         f"{tuple(lin.weight.shape)}/{tuple(lin.bias.shape)}")
                    lin.weight.copy_(torch.as_tensor(w, dtype=_DTYPE))
                    lin.bias.copy_(torch.as_tensor(b, dtype=_DTYPE))
            opt_state = base.optimizer.state_dict()
            for i, _ in enumerate(base.model.parameters()):
                if f"adam_step{i}" not in state:
                    continue
                opt_state["state"][i] = {
                    "step": torch.tensor(float(state[f"adam_step{i}"])),
                    "exp_avg": torch.as_tensor(np.array(state[f"adam_m{i}"]), dtype=_DTYPE),
                    "exp_avg_sq": torch.as_tensor(np.array(state[f"adam_v{i}"]), dtype=_DTYPE)}
            base.optimizer.load_state_dict(opt_state)
        except (KeyError, TypeError, json.JSONDecodeError) as e:
            raise ValueError(f"not a readable herd baseline state ({e})") from e
        return base
