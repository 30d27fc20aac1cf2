"""Policy replay on the explorer's robot: the viewer's ``step_fn`` and ``reset_fn``.

Everything here runs on the viewer's simulation thread, the one owner of the env's
``MjData``: the explorer changes the policy or the robot only through ``Viewer.submit``, so
a replay keeps running while α sliders move (the robot changes under the policy between two
env steps, exactly as ``env.set_alpha`` allows). Without a policy the robot gets zero
actions, which keeps every joint at its servo's mid target.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from herd_core.evaluation import rate_text
from herd_core.policy import GaussianMLPPolicy
from herd_core.tasks import HORIZON, SUCCESS_STEPS


class PolicyMismatch(ValueError):
    """The policy's observation or action size does not fit the task."""


def load_policy_file(path: str | Path) -> GaussianMLPPolicy:
    """A herd ``.npz`` checkpoint or a DAPG pickle, through the core's loader.

    Every failure becomes a ValueError whose message names the file and says what is wrong,
    so the explorer can show it as is.
    """
    from herd_core.transfer import load_policy

    p = Path(path).expanduser()
    try:
        return load_policy(p)
    except FileNotFoundError:
        raise ValueError(f"policy file not found: {p}") from None
    except Exception as e:  # the DAPG loader raises several kinds for a corrupt pickle
        text = str(e) if str(e).startswith(str(p)) else f"{p}: {e}"
        raise ValueError(f"cannot load a policy from {text} (expected a herd .npz "
                         f"checkpoint or a DAPG .pickle)") from e


def check_policy_fits(policy: GaussianMLPPolicy, obs_dim: int, act_dim: int,
                      task: str) -> None:
    """PolicyMismatch with a message a user can act on when the sizes differ."""
    if (policy.obs_dim, policy.act_dim) == (obs_dim, act_dim):
        return
    parts = []
    if policy.obs_dim != obs_dim:
        parts.append(f"it expects observations of size {policy.obs_dim}, but the {task} task "
                     f"gives {obs_dim}")
    if policy.act_dim != act_dim:
        parts.append(f"it outputs {policy.act_dim} actions, but the {task} task takes {act_dim}")
    raise PolicyMismatch("this policy does not fit the task: " + "; ".join(parts)
                         + ". Load a policy trained on this task.")


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success_steps: int
    success: bool
    alpha_mean: float


class Replay:
    """State of the running episode; call only on the simulation thread."""

    def __init__(self, env, seed: int = 0, history: int = 20) -> None:
        self.env = env
        self.task = getattr(getattr(env, "task", None), "name", None) or "this"
        self.obs_dim = int(env.observation_space.shape[0])
        self.act_dim = int(env.action_space.shape[0])
        self.policy: GaussianMLPPolicy | None = None
        self.label = "no policy (zero actions)"
        self.deterministic = True
        self.base_seed = int(seed)
        self.episode = -1
        self.seed = self.base_seed
        self.t = 0
        self.hits = 0
        self.step_success = False
        self.history: deque[EpisodeResult] = deque(maxlen=history)
        self._zero = np.zeros(self.act_dim)
        self._rng = np.random.default_rng(0)
        self.obs = np.zeros(self.obs_dim)
        self.new_episode()

    # -- control (simulation thread) ---------------------------------------------------------
    def set_policy(self, policy: GaussianMLPPolicy | None, label: str) -> None:
        if policy is not None:
            check_policy_fits(policy, self.obs_dim, self.act_dim, self.task)
        self.policy = policy
        self.label = label
        self.new_episode()

    def new_episode(self) -> None:
        """Reset the env with the next seed (a fresh scene) and a fresh noise stream."""
        self.episode += 1
        self.seed = self.base_seed + self.episode
        self.obs, _ = self.env.reset(seed=self.seed)
        # Noise has its own stream, not the scene's (herd_core.sampler's convention).
        self._rng = np.random.default_rng([self.base_seed, self.seed])
        self.t = 0
        self.hits = 0
        self.step_success = False

    # -- Viewer hooks --------------------------------------------------------------------------
    def step(self, model=None, data=None) -> None:
        if self.policy is None:
            action = self._zero
        else:
            action = self.policy.act(self.obs, deterministic=self.deterministic, rng=self._rng)
        self.obs, _, terminated, truncated, info = self.env.step(action)
        self.t += 1
        self.step_success = bool(info["success"])
        self.hits += int(self.step_success)
        if terminated or truncated or self.t >= HORIZON:
            self.history.append(EpisodeResult(self.seed, self.hits, self.hits > SUCCESS_STEPS,
                                              float(np.mean(self.env.alpha))))
            self.new_episode()

    def reset(self, model=None, data=None) -> None:
        self.new_episode()

    # -- display -------------------------------------------------------------------------------
    def markdown(self) -> str:
        ok = self.hits > SUCCESS_STEPS
        flag = "🟢 task achieved this step" if self.step_success else "⚪ not achieved this step"
        lines = [f"**{self.label}**, {'deterministic' if self.deterministic else 'stochastic'}",
                 f"episode {self.episode} (seed {self.seed}): step {self.t}/{HORIZON}, "
                 f"success steps {self.hits} (> {SUCCESS_STEPS} = success"
                 f"{': ✅ reached' if ok else ''})",
                 flag]
        if self.history:
            marks = "".join("✅" if r.success else "❌" for r in self.history)
            wins = sum(r.success for r in self.history)
            lines.append(f"last {len(self.history)} episodes: {marks} "
                         f"({wins / len(self.history):.0%}: {rate_text(wins, len(self.history))})")
        return "  \n".join(lines)
