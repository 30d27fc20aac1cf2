"""The project's policy type: a Gaussian MLP with tanh hidden layers (the DAPG/mjrl architecture).

Sampling runs this numpy forward pass, batched over all environments of a step; training
mirrors the same parameters in torch (``herd_core.rl``). The input/output normalisation of
DAPG is part of the policy so that imported experts run unchanged:

    x = (obs - in_shift) / (in_scale + 1e-8);  h = tanh(W h + b) ...;  mean = y * out_scale + out_shift
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from herd_core.compiled import compiled

_EPS = 1e-8
FORMAT = "herd-gaussian-mlp-v1"


@dataclass
class GaussianMLPPolicy:
    """Diagonal Gaussian policy over a tanh MLP mean.

    ``weights[i]`` is shaped (out, in) like torch's ``nn.Linear``; ``log_std`` is per action.
    """

    weights: list[np.ndarray]
    biases: list[np.ndarray]
    log_std: np.ndarray
    in_shift: np.ndarray
    in_scale: np.ndarray
    out_shift: np.ndarray
    out_scale: np.ndarray
    min_log_std: float = -3.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.weights = [np.ascontiguousarray(w, dtype=np.float64) for w in self.weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float64) for b in self.biases]
        for name in ("log_std", "in_shift", "in_scale", "out_shift", "out_scale"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("policy needs one bias per weight matrix and at least one layer")
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ValueError(f"layer {i}: weight {w.shape} and bias {b.shape} do not match")
            if i and w.shape[1] != self.weights[i - 1].shape[0]:
                raise ValueError(f"layer {i} takes {w.shape[1]} inputs, previous layer gives "
                                 f"{self.weights[i - 1].shape[0]}")
        n, m = self.obs_dim, self.act_dim
        for name, size in (("in_shift", n), ("in_scale", n), ("out_shift", m),
                           ("out_scale", m), ("log_std", m)):
            if getattr(self, name).shape != (size,):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected ({size},)")
        for name in ("weights", "biases"):
            if not all(np.isfinite(a).all() for a in getattr(self, name)):
                raise ValueError(f"policy {name} contain NaN or inf")

    # -- shape ---------------------------------------------------------------------------
    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.weights[-1].shape[0])

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(int(w.shape[0]) for w in self.weights[:-1])

    # -- forward -------------------------------------------------------------------------
    def mean(self, obs: np.ndarray) -> np.ndarray:
        """Mean action for one observation (obs_dim,) or a batch (B, obs_dim)."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"policy expects observations of size {self.obs_dim}, got {obs.shape[-1]}")
        return self._forward(obs)

    def mean_rowwise(self, obs: np.ndarray) -> np.ndarray:
        """``mean`` for a (B, obs_dim) batch, every row rounded as if it were alone.

        Each row goes through the compiled :func:`mean_row`, the forward pass the sampler's
        episodes run (:func:`herd_core.step_kernel.run_policy`); a BLAS gemm may round a row
        differently depending on the batch size and the row's position. Agrees with ``mean``
        to rounding (~1e-15). ``act`` uses it, so an episode is the same bits however it runs."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"mean_rowwise takes a (B, {self.obs_dim}) batch, got shape {obs.shape}")
        args = self.compiled_args()
        return np.array([mean_row(*args, np.ascontiguousarray(row)) for row in obs]).reshape(
            obs.shape[0], self.act_dim)

    def compiled_args(self) -> tuple[tuple, tuple, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The parameters as :func:`mean_row` takes them (before the observation)."""
        return (tuple(self.weights), tuple(self.biases), self.in_shift, self.in_scale,
                self.out_shift, self.out_scale)

    def _forward(self, obs: np.ndarray) -> np.ndarray:
        h = (obs - self.in_shift) / (self.in_scale + _EPS)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w.T + b
            if i < last:
                h = np.tanh(h)
        return h * self.out_scale + self.out_shift

    def act(self, obs: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """Action for ``obs``: the mean, or mean + exp(log_std) * N(0, 1) when stochastic.

        One observation (obs_dim,) is rounded exactly as the sampler rounds each of its rows
        (``mean_rowwise``); a batch goes through ``mean``'s matrix products."""
        obs = np.asarray(obs, dtype=np.float64)
        mu = self.mean_rowwise(obs[None])[0] if obs.ndim == 1 else self.mean(obs)
        if deterministic:
            return mu
        if rng is None:
            raise ValueError("a stochastic action needs an explicit rng (numpy Generator)")
        return mu + np.exp(self.log_std) * rng.standard_normal(mu.shape)

    # -- construction --------------------------------------------------------------------
    @classmethod
    def random(cls, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...] = (32, 32),
               seed: int = 0, init_log_std: float = 0.0) -> GaussianMLPPolicy:
        """A fresh policy: torch-style uniform init, last layer scaled down (mjrl does x0.01)."""
        rng = np.random.default_rng(seed)
        sizes = (obs_dim, *hidden_sizes, act_dim)
        weights, biases = [], []
        for i in range(len(sizes) - 1):
            bound = 1.0 / np.sqrt(sizes[i])
            w = rng.uniform(-bound, bound, size=(sizes[i + 1], sizes[i]))
            b = rng.uniform(-bound, bound, size=sizes[i + 1])
            if i == len(sizes) - 2:
                w, b = w * 0.01, b * 0.01
            weights.append(w)
            biases.append(b)
        return cls(weights=weights, biases=biases, log_std=np.full(act_dim, init_log_std),
                   in_shift=np.zeros(obs_dim), in_scale=np.ones(obs_dim),
                   out_shift=np.zeros(act_dim), out_scale=np.ones(act_dim))

    def copy(self) -> GaussianMLPPolicy:
        return GaussianMLPPolicy(
            weights=[w.copy() for w in self.weights], biases=[b.copy() for b in self.biases],
            log_std=self.log_std.copy(), in_shift=self.in_shift.copy(),
            in_scale=self.in_scale.copy(), out_shift=self.out_shift.copy(),
            out_scale=self.out_scale.copy(), min_log_std=self.min_log_std, meta=dict(self.meta))

    # -- files: plain .npz, loaded with allow_pickle=False ------------------------------
    def save(self, path: str | Path) -> None:
        """Write the policy as an ``.npz`` (atomically: temp file + rename)."""
        path = Path(path)
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)}
        arrays |= {f"b{i}": b for i, b in enumerate(self.biases)}
        arrays |= dict(log_std=self.log_std, in_shift=self.in_shift, in_scale=self.in_scale,
                       out_shift=self.out_shift, out_scale=self.out_scale)
        header = dict(format=FORMAT, layers=len(self.weights), min_log_std=self.min_log_std,
                      meta=self.meta)
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> GaussianMLPPolicy:
        """Read a policy written by :meth:`save`; never unpickles anything."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(bytes(z["header"]).decode())
                if header.get("format") != FORMAT:
                    raise ValueError(f"{path}: not a herd policy file (format {header.get('format')!r})")
                n = int(header["layers"])
                return cls(weights=[z[f"w{i}"] for i in range(n)],
                           biases=[z[f"b{i}"] for i in range(n)],
                           log_std=z["log_std"], in_shift=z["in_shift"], in_scale=z["in_scale"],
                           out_shift=z["out_shift"], out_scale=z["out_scale"],
                           min_log_std=float(header.get("min_log_std", -3.0)),
                           meta=dict(header.get("meta", {})))
        # a cut-short .npz still starts with the zip magic: numpy then raises BadZipFile/EOFError
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
            if isinstance(e, ValueError) and str(e).startswith(str(path)):
                raise
            raise ValueError(f"{path}: not a readable herd policy file ({e})") from e


@compiled
def mean_row(weights, biases, in_shift, in_scale, out_shift, out_scale, x):
    """The mean action of one observation ``x``: each output a sequential sum, so a row's
    bits never depend on what else is computed with it."""
    h = (x - in_shift) / (in_scale + _EPS)
    last = len(weights) - 1
    for i in range(len(weights)):
        w, b = weights[i], biases[i]
        y = np.empty(w.shape[0])
        for j in range(w.shape[0]):
            s = 0.0
            for k in range(w.shape[1]):
                s += w[j, k] * h[k]
            y[j] = s + b[j]
        h = np.tanh(y) if i < last else y
    return h * out_scale + out_shift
