"""Policy optimisation for HERD: GAE, the value baseline, and mjrl-style NPG over the project's
:class:`~herd_core.policy.GaussianMLPPolicy` (numpy for sampling, a float64 torch mirror for
training).

Submodules are imported lazily by their users: ``gae`` is numpy only, the others need torch.
"""

from herd_core.rl.gae import batch_targets, discounted_returns, gae_advantages

__all__ = ["batch_targets", "discounted_returns", "gae_advantages"]
