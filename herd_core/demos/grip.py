"""Grip refinement: turn a retargeted demonstration's grasp into one the simulated hand holds.

Why. :mod:`herd_core.demos.retarget` matches the ADROIT fingertips and knuckles to the human's
and pushes the hand out of the object; it says nothing about whether the rigid, larger ADROIT
hand *grips* there. On the DexMV mustard sample it does not: from every frame of the carry
(80–111), closing every finger fully with the bottle pinned in place leaves no pair of
opposing contacts (:func:`herd_core.tasks.ycb.grips`), and once released the bottle falls
within 0.1–0.3 s; the retargeted squeeze targets even push it down (the contact forces on it
sum to 13–18 N downward at frame 90: the fingers sit on its tapering shoulder). Yet the grasp
is close: at frame 90, 5 of 60 random corrections of the arm pose within 4 cm and 0.4 rad
grip the bottle for all of a 0.6 s hold. A reverse curriculum (:mod:`herd_core.curriculum`)
needs demonstration states that are grasps, since its first stages start there.

Method (deterministic given ``seed``), on the ADROIT hand in the task's scene:

1. The grasp segment runs from ``lead_frames`` before lift-off (the first frame where the
   object is ``lift`` m above its start height) to the last frame: the robot keeps its grip
   to the end, where the task's success is judged, even where the human let go.
2. Frame by frame along the segment, candidates are the previous frame's correction plus a
   uniform draw from ``step_box`` (the segment's first frame: zero plus ``first_box``,
   ``first_trials`` of them). A correction is added to the six arm joints (slides in m,
   rotations in rad). Each candidate is simulated: the hand at rest at the corrected pose,
   the object pinned at the frame's pose for ``settle_steps`` while the fingers servo to the
   *closure targets* (flexion joints of the four fingers at their upper limits; the thumb at
   the IK pose plus ``thumb_squeeze`` times the penetration penalty's push-out, i.e. toward
   the human's thumb inside the object), then released for ``hold_steps`` while the arm
   carries on along the demonstration (its IK arm poses of the next frames, in the
   demonstration's time, plus the correction; the fingers keep their closure targets). Its
   score is the number of gripped steps of the hold, minus ``lag_cost`` per metre the object
   fell behind the demonstration's (the largest distance between the two during the hold),
   minus ``change_cost`` per unit of change from the previous correction (1 cm or 0.1 rad =
   1). Why carry: a hold with the arm at rest passed grasps that the lift shakes loose; on the
   mustard sample, an open-loop replay of such states dropped the bottle from every frame
   before 78 and kept it from every frame after.
3. The segment's first state is the chosen candidate's hand at the end of the settle, the
   object at rest at the frame's pose. The later states are one simulated carry from there,
   the object free: the arm servos through the IK poses plus each frame's chosen correction
   (a frame where no candidate grips keeps the previous one), the fingers keep the first
   frame's closure targets; each frame's state is the simulator's (hand and object) at its
   time, and its targets are the corrected arm pose and those closure targets. Why one carry:
   states refined frame by frame, each a grasp settled on its own, did not join up. On the
   mustard sample an open-loop replay of them dropped the bottle from every frame before 74
   (held 82-117 steps); replayed from any frame of the carry, the bottle is held for 196-200
   of 200 steps and reaches the target from every frame from 69 on.
4. The approach into the grasp is simulated, not interpolated: from the IK state of frame
   ``first - ramp_frames - 1``, the hand servos to targets that move, frame by frame in the
   demonstration's time (about 3.3 env steps a frame at 30 fps), through the IK states (with
   the penetration penalty: the hand outside the object) to the first frame's closure
   targets, the arm correction blended in linearly, with the object pinned at the
   demonstration's pose; the ``ramp_frames`` states are the simulator's at those frames' times.
   On the mustard sample this approach closes into a grip held for the whole test; through
   the IK joints without the penalty (fingers inside the bottle) it grips nothing.
   Contacts keep the hand out of the object, and the rollout then closes the grasp exactly as
   a candidate of step 2 does, so the report says whether the approach leads into a grip.
   Why: interpolated states were not states the hand reaches. A linear blend of the
   correction drove the mustard sample's open IK fingers up to 46 mm into the bottle; limiting
   the blend to 5 mm of penetration left weights of 0.05–0.09, and the hand jumped 3 cm into
   the grip pose at the segment's first frame. Finite-difference velocities between states
   refined frame by frame were no better (finger joints at 10–22 rad/s around the grasp's
   start), so every refined state carries the simulator's velocities instead.

The result is a :class:`RetargetResult` with the refined ``hand_qpos`` and
``hand_qvel`` from step 4 on, and ``hand_targets``; the object's states are the simulated carry's
after the first grasp (zero velocity where it was pinned). A run defines its task by the IK
result (``ycb:<object>@retarget.npz``: the demonstration's first and last object poses), so the
refined file gives starting states and demonstration actions, not the goal.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from herd_core.demos.retarget import JOINT_NAMES, RetargetResult
from herd_core.tasks import FRAME_SKIP

ARM = slice(0, 6)          # ARTx, ARTy, ARTz, ARRx, ARRy, ARRz in gym order
_UNIT = np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1])   # what counts as 1 in change_cost


@dataclass(frozen=True)
class GripConfig:
    trials: int = 60                 # candidates per frame after the first
    first_trials: int = 400          # candidates at the segment's first frame
    first_box: tuple[float, float] = (0.04, 0.4)    # (m, rad) half-widths of the first search
    step_box: tuple[float, float] = (0.01, 0.1)     # (m, rad) half-widths frame to frame
    settle_steps: int = 30           # env steps with the object pinned while the hand closes
    hold_steps: int = 60             # env steps after release that test the grip
    thumb_squeeze: float = 2.0
    lead_frames: int = 5
    lift: float = 0.01               # m above the start height that marks lift-off
    ramp_frames: int = 10            # simulated approach frames before the segment
    lag_cost: float = 100.0          # score per m the object fell behind the demonstration
    change_cost: float = 1.0         # score per unit of correction change (see _UNIT)
    seed: int = 0

    def __post_init__(self) -> None:
        counts = ("trials", "first_trials", "settle_steps", "hold_steps")
        for name in counts:
            if getattr(self, name) < 1:
                raise ValueError(f"GripConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lead_frames", "ramp_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"GripConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("first_box", "step_box"):
            box = getattr(self, name)
            if len(box) != 2 or min(box) < 0:
                raise ValueError(f"GripConfig.{name} must be two half-widths >= 0, got {box}")
        if not self.lift > 0:
            raise ValueError(f"GripConfig.lift must be > 0, got {self.lift}")


@dataclass(frozen=True)
class GripReport:
    first_frame: int               # the grasp segment's first frame
    lift_off: int
    correction: np.ndarray         # (T, 6) added to the arm joints (ramp and segment)
    ramp_weight: np.ndarray        # (T,) share of the first correction in the ramp, nan elsewhere
    gripped_steps: np.ndarray      # (T,) of the hold test, -1 outside the segment
    lag: np.ndarray                # (T,) m the object fell behind the demo's in it, nan outside
    ramp_gripped: int              # gripped steps when the simulated approach closes the grasp
    ramp_penetration: float        # m, deepest hand-object penetration in the approach states
    carried_frames: int = 0        # frames after the first grasp where the carry grips

    def summary(self) -> str:
        seg = self.gripped_steps[self.first_frame:]
        held = int((seg > 0).sum())
        full = int((seg == seg.max()).sum()) if seg.size else 0
        shift = np.abs(self.correction[self.first_frame:])
        return (f"grasp segment: frames {self.first_frame}-{len(self.gripped_steps) - 1} "
                f"(lift-off at {self.lift_off}); gripped after release on {held} of {seg.size} "
                f"frames ({full} for the whole hold); median gripped steps "
                f"{float(np.median(seg)):.0f}; arm correction up to "
                f"{1000 * shift[:, :3].max():.0f} mm and {shift[:, 3:].max():.2f} rad; the "
                f"carry from frame {self.first_frame} grips on {self.carried_frames} of "
                f"{seg.size - 1} frames; the "
                f"simulated approach grips for {self.ramp_gripped} steps "
                f"(penetration up to {1000 * self.ramp_penetration:.1f} mm)")


    def to_json(self) -> dict:
        """The report as JSON values (``grip.json`` of an expert run, ``--report`` here)."""
        return {"summary": self.summary(), "first_frame": self.first_frame,
                "lift_off": self.lift_off, "gripped_steps": self.gripped_steps.tolist(),
                "lag": [None if not np.isfinite(x) else round(float(x), 6) for x in self.lag],
                "correction": self.correction.round(6).tolist(),
                "carried_frames": self.carried_frames, "ramp_gripped": self.ramp_gripped,
                "ramp_penetration": self.ramp_penetration,
                "ramp_weight": [None if np.isnan(w) else float(w) for w in self.ramp_weight]}


def grasp_segment(object_z: np.ndarray, lead_frames: int, lift: float) -> tuple[int, int]:
    """(first frame of the grasp segment, lift-off frame) of an object height trajectory."""
    z = np.asarray(object_z, float)
    above = np.flatnonzero(z > z[0] + lift)
    if above.size == 0:
        raise ValueError(f"the object never rises {lift} m above its start height: the "
                         "demonstration has no lift, so there is no grasp to refine")
    lift_off = int(above[0])
    return max(0, lift_off - lead_frames), lift_off


@dataclass(frozen=True)
class _Trial:
    score: float            # gripped steps minus the lag cost (not the change cost)
    gripped: int            # steps of the hold the object stayed gripped
    lag: float              # m the object fell behind the demonstration's during the hold
    qpos: np.ndarray        # the settled hand
    qvel: np.ndarray
    target: np.ndarray      # the closure targets


class _Trials:
    """Simulates candidate corrections at one frame (one env, reset for every trial)."""

    def __init__(self, retarget_path: Path, result: RetargetResult, config: GripConfig) -> None:
        from herd_core.env import make_env

        self.result, self.config = result, config
        self.env = make_env(f"ycb:{result.object_name}@{retarget_path}", "adroit", seed=0)
        m = self.env.model
        if m.nu != len(JOINT_NAMES):
            raise ValueError(f"expected the ADROIT hand's {len(JOINT_NAMES)} actuators, "
                             f"the scene has {m.nu}")
        names = list(JOINT_NAMES)
        self.flex = np.array([i for i, n in enumerate(names)
                              if n[:2] in ("FF", "MF", "RF", "LF") and n[-1] in "012"])
        self.thumb = np.array([i for i, n in enumerate(names) if n.startswith("TH")])
        self.upper = m.actuator_ctrlrange[:, 1].copy()   # gym order, as the joints
        self.steps_per_frame = 1.0 / (result.fps * m.opt.timestep * FRAME_SKIP)

    def closure_targets(self, t: int, q: np.ndarray) -> np.ndarray:
        r = self.result
        target = q.copy()
        target[self.flex] = self.upper[self.flex]
        push_out = r.hand_qpos_without_penalty[t, self.thumb] - r.hand_qpos[t, self.thumb]
        target[self.thumb] = q[self.thumb] + self.config.thumb_squeeze * push_out
        return target

    def run(self, t: int, correction: np.ndarray) -> _Trial:
        """Candidate ``correction`` at frame ``t``, the hand starting at rest."""
        q = self.result.hand_qpos[t].copy()
        q[ARM] += correction
        pose = self.result.object_pose[t]
        self.env.reset(seed=0, options={"start": {
            "hand_qpos": q, "hand_qvel": np.zeros_like(q), "object_pose": pose,
            "object_vel": np.zeros(6)}})
        return self._close_and_hold(t, self.closure_targets(t, q), correction)

    def _along(self, values: np.ndarray, u: float) -> np.ndarray:
        """``values`` (per frame) at fractional frame ``u``, held at the last frame."""
        k = min(int(u), len(values) - 1)
        if k + 1 >= len(values):
            return values[-1]
        return values[k] + (u - k) * (values[k + 1] - values[k])

    def _close_and_hold(self, t: int, target: np.ndarray, correction: np.ndarray) -> _Trial:
        """Close on the object pinned at frame ``t``'s pose for ``settle_steps``, then release
        it and carry it along the demonstration for ``hold_steps``."""
        env, cfg, r = self.env, self.config, self.result
        task, d = env.task, env.data
        pose = r.object_pose[t]
        action = env.action_for_targets(target)
        for _ in range(cfg.settle_steps):
            env.step(action)
            self._pin(pose)
        settled_q, settled_v = env.hand_qpos(), env.hand_qvel()
        gripped, lag = 0, 0.0
        if task.held(d):
            carry = target.copy()
            for n in range(1, cfg.hold_steps + 1):
                u = t + n / self.steps_per_frame
                carry[ARM] = self._along(r.hand_qpos[:, ARM], u) + correction
                env.step(env.action_for_targets(carry))
                gripped += bool(task.held(d))
                demo_pos = self._along(r.object_pose[:, :3], u)
                lag = max(lag, float(np.linalg.norm(task.positions(d)[0] - demo_pos)))
        else:
            lag = float("inf")
        return _Trial(gripped - cfg.lag_cost * min(lag, 1.0), gripped, lag, settled_q,
                      settled_v, target)

    def _pin(self, pose: np.ndarray) -> None:
        self.env.task.set_object_state(self.env.model, self.env.data, pose, None)
        mujoco.mj_forward(self.env.model, self.env.data)

    def approach(self, start: int, first: int, targets: np.ndarray, correction: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, float, _Trial]:
        """Servo from frame ``start``'s IK state through ``targets`` (frames start..first),
        in the demonstration's time, the object pinned at each frame's pose. Returns the hand
        (qpos, qvel) at frames start+1..first-1, the deepest penetration there, and the trial
        of closing the grasp at the end."""
        env, r = self.env, self.result
        steps_per_frame = self.steps_per_frame
        env.reset(seed=0, options={"start": {
            "hand_qpos": r.hand_qpos[start], "hand_qvel": r.hand_qvel[start],
            "object_pose": r.object_pose[start], "object_vel": np.zeros(6)}})
        at = {int(round(k * steps_per_frame)): k for k in range(1, first - start)}
        qpos, qvel, deepest = [], [], 0.0
        for n in range(1, int(round((first - start) * steps_per_frame)) + 1):
            u = min(n / steps_per_frame, first - start)      # frames since start
            env.step(env.action_for_targets(self._along(targets, u)))
            self._pin(r.object_pose[start + int(round(u))])
            if n in at:
                qpos.append(env.hand_qpos())
                qvel.append(env.hand_qvel())
                deepest = max(deepest, env.task.hand_penetration(env.data))
        shape = (-1, len(JOINT_NAMES))
        return (np.array(qpos).reshape(shape), np.array(qvel).reshape(shape), deepest,
                self._close_and_hold(first, targets[-1], correction))

    def carry(self, first: int, start_q: np.ndarray, start_v: np.ndarray,
              closure: np.ndarray, correction: np.ndarray) -> dict[str, np.ndarray]:
        """One rollout from frame ``first``'s grasp to the last frame, the object free: the arm
        servos through the IK poses plus each frame's correction, the fingers keep the first
        frame's closure targets. Frame by frame (first+1 ..): the hand's and the object's states,
        the targets, and whether the object is gripped."""
        env, r = self.env, self.result
        task, m, d = env.task, env.model, env.data
        n = r.length
        env.reset(seed=0, options={"start": {
            "hand_qpos": start_q, "hand_qvel": start_v, "object_pose": r.object_pose[first],
            "object_vel": np.zeros(6)}})
        at = {int(round((k - first) * self.steps_per_frame)): k for k in range(first + 1, n)}
        out = {key: [] for key in ("hand_qpos", "hand_qvel", "object_pose", "object_vel",
                                   "targets", "gripped")}
        target, twist = closure.copy(), np.empty(6)
        for step in range(1, max(at, default=0) + 1):
            u = first + step / self.steps_per_frame
            target[ARM] = self._along(r.hand_qpos[:, ARM], u) + correction[min(int(u), n - 1)]
            env.step(env.action_for_targets(target))
            k = at.get(step)
            if k is None:
                continue
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, task.obj_body, twist, 0)
            frame_target = closure.copy()
            frame_target[ARM] = r.hand_qpos[k, ARM] + correction[k]
            out["hand_qpos"].append(env.hand_qpos())
            out["hand_qvel"].append(env.hand_qvel())
            out["object_pose"].append(np.concatenate([d.xpos[task.obj_body], d.xquat[task.obj_body]]))
            out["object_vel"].append(np.concatenate([twist[3:], twist[:3]]))   # linear, angular
            out["targets"].append(frame_target)
            out["gripped"].append(bool(task.held(d)))
        return {key: np.array(v) for key, v in out.items()}

    def close(self) -> None:
        self.env.close()


def refine_grip(retarget_path: str | Path, config: GripConfig = GripConfig(),
                progress=None) -> tuple[RetargetResult, GripReport]:
    """The demonstration in ``retarget_path`` with its grasp refined (see the module doc)."""
    path = Path(retarget_path).resolve()
    r = RetargetResult.load(path)
    first, lift_off = grasp_segment(r.object_pose[:, 2], config.lead_frames, config.lift)
    n = r.length
    rng = np.random.default_rng(config.seed)
    qpos, qvel, targets = r.hand_qpos.copy(), r.hand_qvel.copy(), r.targets.copy()
    object_pose, object_vel = r.object_pose.copy(), r.object_vel.copy()
    correction = np.zeros((n, 6))
    gripped = np.full(n, -1, dtype=int)
    lag = np.full(n, np.nan)
    ramp = np.full(n, np.nan)
    trials = _Trials(path, r, config)
    try:
        prev = np.zeros(6)
        for t in range(first, n):
            start = t == first
            box = np.array(config.first_box if start else config.step_box)
            half = np.repeat(box, 3)
            count = config.first_trials if start else config.trials
            candidates = [prev] + [prev + rng.uniform(-half, half) for _ in range(count - 1)]
            best: tuple[float, np.ndarray, _Trial] | None = None
            fallback = None
            for k, c in enumerate(candidates):
                trial = trials.run(t, c)
                score = trial.score - config.change_cost * float(np.abs((c - prev) / _UNIT).sum())
                if k == 0:   # candidates[0] is prev: what the frame keeps if nothing grips
                    fallback = (0.0, c, trial)
                if trial.gripped > 0 and (best is None or score > best[0]):
                    best = (score, c, trial)
            if best is None:     # nothing grips here: keep going with the previous correction
                assert fallback is not None
                best = fallback
            _, prev, trial = best
            correction[t], gripped[t], lag[t] = prev, trial.gripped, trial.lag
            qpos[t], qvel[t], targets[t] = trial.qpos, trial.qvel, trial.target
            object_vel[t] = 0.0          # as tested: pinned, then released at rest
            if progress is not None:
                progress(t, first, n, int(gripped[t]))
        # the segment's states are one carry from its first grasp (see the module doc, 3)
        carried = trials.carry(first, qpos[first], qvel[first], targets[first], correction)
        rest = np.arange(first + 1, n)
        if rest.size:
            qpos[rest], qvel[rest] = carried["hand_qpos"], carried["hand_qvel"]
            object_pose[rest], object_vel[rest] = carried["object_pose"], carried["object_vel"]
            targets[rest] = carried["targets"]
        carried_frames = int(carried["gripped"].sum()) if rest.size else 0
        ramp_gripped, deepest = 0, 0.0
        start = max(0, first - config.ramp_frames - 1)
        if first > start:        # the approach: from start's IK state into the first grasp
            frames = np.arange(start, first + 1)
            weight = (frames - start) / (first - start)
            plan = np.vstack([r.hand_qpos[start:first], targets[first]])
            plan[:-1, ARM] += weight[:-1, None] * correction[first]
            ramp_q, ramp_v, deepest, closing = trials.approach(start, first, plan,
                                                               correction[first])
            inner = frames[1:-1]
            qpos[inner], qvel[inner], targets[inner] = ramp_q, ramp_v, plan[1:-1]
            object_vel[inner] = 0.0
            correction[inner] = weight[1:-1, None] * correction[first]
            ramp[inner] = weight[1:-1]
            ramp_gripped = closing.gripped
    finally:
        trials.close()
    refined = dataclasses.replace(r, hand_qpos=qpos, hand_qvel=qvel, object_pose=object_pose,
                                  object_vel=object_vel, hand_targets=targets)
    return refined, GripReport(first_frame=first, lift_off=lift_off, correction=correction,
                               gripped_steps=gripped, lag=lag, ramp_weight=ramp,
                               ramp_gripped=ramp_gripped, ramp_penetration=deepest,
                               carried_frames=carried_frames)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m herd_core.demos.grip",
                                description="refine a retargeted demonstration's grasp by "
                                "simulation (prints the report)")
    p.add_argument("--demo", type=Path, required=True, help="retarget.npz (RetargetResult)")
    p.add_argument("--out", type=Path, required=True, help="where to write the refined .npz")
    p.add_argument("--trials", type=int, default=GripConfig.trials)
    p.add_argument("--first-trials", type=int, default=GripConfig.first_trials)
    p.add_argument("--hold-steps", type=int, default=GripConfig.hold_steps)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report", type=Path, help="also write the report here (JSON)")
    args = p.parse_args(argv)
    from herd_core.mujoco_warnings import route_mujoco_warnings

    route_mujoco_warnings()
    if not args.demo.is_file():
        p.error(f"demonstration not found: {args.demo}")
    cfg = GripConfig(trials=args.trials, first_trials=args.first_trials,
                     hold_steps=args.hold_steps, seed=args.seed)

    def progress(t: int, first: int, n: int, steps: int) -> None:
        print(f"frame {t} ({t - first + 1}/{n - first}): gripped {steps} steps", flush=True)

    refined, report = refine_grip(args.demo, cfg, progress)
    refined.save(args.out)
    if args.report is not None:
        args.report.write_text(json.dumps(report.to_json(), indent=1))
    print(report.summary())
    return 0


__all__ = ["GripConfig", "GripReport", "grasp_segment", "main", "refine_grip"]


if __name__ == "__main__":
    raise SystemExit(main())
