"""A float64 torch mirror of :class:`~herd_core.policy.GaussianMLPPolicy` for training.

Sampling stays in numpy; an update copies the policy in (:meth:`TorchGaussianMLP.from_policy`),
differentiates, and copies it back out (:meth:`TorchGaussianMLP.to_policy`).  float64 keeps the
mirror bit-compatible with the numpy forward pass and the CG solve well conditioned.

Trainable: the weights, biases and ``log_std``.  The DAPG input/output normalisation constants
are buffers, fixed during training, so imported experts keep their scaling.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from herd_core.policy import GaussianMLPPolicy

_EPS = 1e-8  # same as herd_core.policy: part of the normalisation, not a fudge
_DTYPE = torch.float64


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=_DTYPE)


class TorchGaussianMLP(nn.Module):
    """Diagonal Gaussian over a tanh MLP mean; parameters ordered (w0, b0, w1, b1, ..., log_std)."""

    # Buffers, declared for type checkers (nn.Module's __getattr__ is typed Tensor | Module).
    in_shift: torch.Tensor
    in_scale: torch.Tensor
    out_shift: torch.Tensor
    out_scale: torch.Tensor

    def __init__(self, policy: GaussianMLPPolicy) -> None:
        super().__init__()
        self.weights = nn.ParameterList(nn.Parameter(_t(w).clone()) for w in policy.weights)
        self.biases = nn.ParameterList(nn.Parameter(_t(b).clone()) for b in policy.biases)
        self.log_std = nn.Parameter(_t(policy.log_std).clone())
        self.register_buffer("in_shift", _t(policy.in_shift).clone())
        self.register_buffer("in_scale", _t(policy.in_scale).clone())
        self.register_buffer("out_shift", _t(policy.out_shift).clone())
        self.register_buffer("out_scale", _t(policy.out_scale).clone())
        self.min_log_std = float(policy.min_log_std)
        self.meta = dict(policy.meta)

    @classmethod
    def from_policy(cls, policy: GaussianMLPPolicy) -> TorchGaussianMLP:
        return cls(policy)

    def to_policy(self) -> GaussianMLPPolicy:
        """A numpy policy with copies of the current parameters (meta and min_log_std kept)."""
        def arr(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().copy()
        return GaussianMLPPolicy(
            weights=[arr(w) for w in self.weights], biases=[arr(b) for b in self.biases],
            log_std=arr(self.log_std), in_shift=arr(self.in_shift), in_scale=arr(self.in_scale),
            out_shift=arr(self.out_shift), out_scale=arr(self.out_scale),
            min_log_std=self.min_log_std, meta=dict(self.meta))

    # -- forward -------------------------------------------------------------------------
    @property
    def act_dim(self) -> int:
        return int(self.log_std.shape[0])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean action for a batch (B, obs_dim)."""
        h = (obs - self.in_shift) / (self.in_scale + _EPS)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.nn.functional.linear(h, w, b)
            if i < last:
                h = torch.tanh(h)
        return h * self.out_scale + self.out_shift

    def log_likelihood(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log pi(act | obs) per sample, shape (B,), including the Gaussian constant."""
        mean = self(obs)
        z = (act - mean) * torch.exp(-self.log_std)
        return (-0.5 * (z * z).sum(-1) - self.log_std.sum()
                - 0.5 * self.act_dim * math.log(2.0 * math.pi))

    def mean_kl(self, obs: torch.Tensor, old_mean: torch.Tensor,
                old_log_std: torch.Tensor) -> torch.Tensor:
        """Batch mean of KL(old || current) between diagonal Gaussians.

        KL(old || new) is what mjrl differentiates for its Fisher-vector products; at the old
        parameters its Hessian is the Fisher matrix either way round.
        """
        mean = self(obs)
        var = torch.exp(2.0 * self.log_std)
        old_var = torch.exp(2.0 * old_log_std)
        per_dim = ((old_mean - mean) ** 2 + old_var - var) / (2.0 * var) + self.log_std - old_log_std
        return per_dim.sum(-1).mean()

    # -- flat parameters -----------------------------------------------------------------
    def trainable(self) -> list[nn.Parameter]:
        """Parameters in flat-vector order: per layer weight then bias, then log_std."""
        params: list[nn.Parameter] = []
        for w, b in zip(self.weights, self.biases, strict=True):
            params += [w, b]
        params.append(self.log_std)
        return params

    @property
    def num_params(self) -> int:
        return sum(p.numel() for p in self.trainable())

    def get_flat(self) -> np.ndarray:
        return torch.cat([p.detach().reshape(-1) for p in self.trainable()]).cpu().numpy()

    def set_flat(self, flat: np.ndarray) -> None:
        """Load a flat parameter vector (order of :meth:`trainable`), then clamp log_std."""
        vec = np.asarray(flat, dtype=np.float64)
        if vec.shape != (self.num_params,):
            raise ValueError(f"flat parameters must have shape ({self.num_params},), got {vec.shape}")
        if not np.isfinite(vec).all():
            raise ValueError("flat parameters contain NaN or inf")
        offset = 0
        with torch.no_grad():
            for p in self.trainable():
                n = p.numel()
                p.copy_(_t(vec[offset:offset + n]).reshape(p.shape))
                offset += n
        self.clamp_log_std()

    def clamp_log_std(self) -> None:
        """Keep log_std >= min_log_std (mjrl clamps after every update)."""
        with torch.no_grad():
            self.log_std.clamp_(min=self.min_log_std)


def flat_grad(output: torch.Tensor, params: list[nn.Parameter], *,
              create_graph: bool = False, retain_graph: bool | None = None) -> torch.Tensor:
    """d output / d params as one flat tensor (zeros for parameters output does not use)."""
    grads = torch.autograd.grad(output, params, create_graph=create_graph,
                                retain_graph=retain_graph, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1)
                      for g, p in zip(grads, params, strict=True)])
