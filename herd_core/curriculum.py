"""Reverse curriculum along a demonstration (paper, appendix B, "Curriculum for Learning Expert
Policy on Dexterous Robot").

A state-only demonstration (the retargeted hand and object trajectory of a visual demo) cannot be
imitated action by action, but the simulator can be *reset* to any of its states. Stage 0 starts
every episode from demonstration states just before the end, where a few exploratory actions
reach the goal; each later stage starts a little earlier along the demonstration, so that the
policy only has to reach the states the previous stage already solved from. The stages are:

1. ``demo``: stage k samples each episode's start frame uniformly from the k-th window of
   ``stage_frames`` frames counted back from the last frame (velocities included);
2. ``bridge``: the demonstration's first frame is rarely the task's own initial state (the human
   hand enters the camera's view from wherever it was; the task resets the ADROIT hand to its
   zero posture). ``bridge_stages`` stages start the hand at ``(1 - w)·q_demo[0] + w·q_reset``
   for w = 1/(B+1) … B/(B+1), at rest, with the object at its first pose;
3. ``task``: the task's own reset, the real initial state. The curriculum ends here; training
   continues on it until the policy is good enough (the caller's stopping rule).

End: ``end_frame`` cuts the demonstration after its last *goal state*. The caller passes the
last frame whose state the task already counts as a success (``herd expert`` checks every
frame), because frames after it are not goal states: in the mustard sample the bottle is at the
target from frame 101 on, but from frame 112 the retargeted fingers (kept outside the object by
the penetration penalty) no longer touch it, so starting there asks for a new grasp, not for
the last few steps of the demonstrated one.

Replay: a stage's batch also starts a fraction ``replay`` of its episodes from the stages already
passed (uniformly over the demonstration frames after the current window; at the bridge and final
stages, over the whole demonstration). Without it the policy forgets: while it explores a new,
still unsolved window it gets no successes, hence no gradient but noise, and drifts away from
what solved the later frames (measured: after ~50 iterations on an unsolved window, the frames
just after it went from 60 % to 0 %). Only the current stage's episodes decide moving on.
Uniform replay spreads thin over a long demonstration: at the mustard sample's frames 67-69,
with 20 replay episodes a batch over 42 passed frames, the policy went in 200 iterations from
passing frames 70-72 to 0-4 % from frame 72 while frames 85-95 stayed at 90-100 %. The frames
just after the window are the ones the current stage's episodes have to reach, so with
``replay_recent`` = N half of the replay episodes (rounded down) start from the N frames right
after the window and the rest from all passed frames; at the bridge and final stages "right
after" is the demonstration's first N frames.

Moving on is the caller's decision (``herd expert`` steps back when the current stage's
episodes of a training batch succeed at the configured rate). Everything here is pure and
deterministic given the generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DemoStates:
    """The simulator states of a demonstration, one per frame (world frame, gym joint order)."""

    hand_qpos: np.ndarray    # (T, n_hand)
    hand_qvel: np.ndarray    # (T, n_hand)
    object_pose: np.ndarray  # (T, 7) pos + quat wxyz
    object_vel: np.ndarray   # (T, 6) linear, angular

    def __post_init__(self) -> None:
        t, n = self.hand_qpos.shape if self.hand_qpos.ndim == 2 else (0, 0)
        shapes = {"hand_qpos": (t, n), "hand_qvel": (t, n), "object_pose": (t, 7),
                  "object_vel": (t, 6)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value.shape != shape or not np.isfinite(value).all():
                raise ValueError(f"DemoStates.{name} must be finite with shape {shape}, "
                                 f"got {value.shape}")
        if t < 2:
            raise ValueError(f"a demonstration needs at least 2 frames, got {t}")

    @property
    def length(self) -> int:
        return int(self.hand_qpos.shape[0])

    def state(self, frame: int) -> dict[str, np.ndarray]:
        """Frame ``frame`` as an env start state (``HerdEnv.reset(options={"start": ...})``)."""
        return {"hand_qpos": self.hand_qpos[frame].copy(), "hand_qvel": self.hand_qvel[frame].copy(),
                "object_pose": self.object_pose[frame].copy(),
                "object_vel": self.object_vel[frame].copy()}


@dataclass(frozen=True)
class ReverseCurriculum:
    states: DemoStates
    reset_hand_qpos: np.ndarray   # the task's own initial hand posture (gym order)
    stage_frames: int = 10
    bridge_stages: int = 3
    replay: float = 0.5
    end_frame: int | None = None   # the last frame used (default: the last one); see below
    replay_recent: int = 0         # frames just after the window that half the replay comes
                                   # from (0: all replay uniform over the passed frames)

    def __post_init__(self) -> None:
        if not 0 <= self.replay < 1:
            raise ValueError(f"replay must lie in [0, 1), got {self.replay}")
        if self.stage_frames < 1:
            raise ValueError(f"stage_frames must be >= 1, got {self.stage_frames}")
        if self.bridge_stages < 0:
            raise ValueError(f"bridge_stages must be >= 0, got {self.bridge_stages}")
        if self.replay_recent < 0:
            raise ValueError(f"replay_recent must be >= 0, got {self.replay_recent}")
        if self.reset_hand_qpos.shape != self.states.hand_qpos.shape[1:]:
            raise ValueError("reset_hand_qpos must have one entry per hand joint")
        if self.end_frame is not None and not 0 <= self.end_frame < self.states.length:
            raise ValueError(f"end_frame must be in 0..{self.states.length - 1}, "
                             f"got {self.end_frame}")

    @property
    def last(self) -> int:
        return self.states.length - 1 if self.end_frame is None else int(self.end_frame)

    @property
    def demo_stages(self) -> int:
        return -(-(self.last + 1) // self.stage_frames)   # ceil(frames / window)

    @property
    def n_stages(self) -> int:
        """Stages including the final one (the task's reset)."""
        return self.demo_stages + self.bridge_stages + 1

    def is_final(self, stage: int) -> bool:
        return stage >= self.n_stages - 1

    def window(self, stage: int) -> tuple[int, int]:
        """[first, last] start frames of demo stage ``stage`` (0 = the frames before the end)."""
        last = self.last - stage * self.stage_frames
        return max(0, last - self.stage_frames + 1), last

    def describe(self, stage: int) -> str:
        stage = self._check(stage)
        if stage < self.demo_stages:
            lo, hi = self.window(stage)
            return f"demo frames {lo}-{hi} of {self.states.length}"
        if not self.is_final(stage):
            b = stage - self.demo_stages + 1
            return f"bridge {b}/{self.bridge_stages} (w = {b / (self.bridge_stages + 1):.2f})"
        return "task reset (the real initial state)"

    def starts(self, stage: int, rng: np.random.Generator, n: int
               ) -> tuple[list[dict | None], np.ndarray]:
        """Start states of ``n`` episodes of ``stage`` (None = the task's own reset), and which
        of them are the stage's own (the others replay passed stages; the first
        ``n - round(replay·n)`` episodes are the stage's own)."""
        stage = self._check(stage)
        n_replay = int(round(self.replay * n)) if stage > 0 else 0
        own = n - n_replay
        if self.is_final(stage):
            starts: list[dict | None] = [None] * own
        elif stage < self.demo_stages:
            lo, hi = self.window(stage)
            starts = [self.states.state(int(f)) for f in rng.integers(lo, hi + 1, size=own)]
        else:
            w = (stage - self.demo_stages + 1) / (self.bridge_stages + 1)
            first = self.states.state(0)
            first["hand_qpos"] = (1 - w) * first["hand_qpos"] + w * self.reset_hand_qpos
            first["hand_qvel"] = np.zeros_like(first["hand_qvel"])
            first["object_vel"] = np.zeros(6)
            starts = [{k: v.copy() for k, v in first.items()} for _ in range(own)]
        passed_from = self.window(stage)[1] + 1 if stage < self.demo_stages else 0
        n_recent = n_replay // 2 if self.replay_recent > 0 and passed_from <= self.last else 0
        recent_to = min(passed_from + self.replay_recent - 1, self.last)
        frames = rng.integers(passed_from, self.last + 1, size=n_replay - n_recent)
        if n_recent:
            frames = np.concatenate([rng.integers(passed_from, recent_to + 1, size=n_recent),
                                     frames])
        starts += [self.states.state(int(f)) for f in frames]
        return starts, np.arange(n) < own

    def _check(self, stage: int) -> int:
        if not 0 <= int(stage) < self.n_stages:
            raise ValueError(f"stage must be in 0..{self.n_stages - 1}, got {stage}")
        return int(stage)
