"""When each stage of the door task happens: a run's policy on its robot beside the DAPG
expert on F(0), scene for scene.

Per episode it notes the first env step at which the palm comes within 5 cm of the handle,
the latch passes ``HANDLE_TURNED``, the door passes ``DOOR_MOVED`` and the door reaches
``OPEN_ANGLE`` (success counts steps at or past it). Episodes run past the task's 200 steps
(``--steps``, default 400), so that a failure can be told *late* (the door opens after step
200: the robot or the policy is too slow for the time limit) from *stuck* (it never opens:
a stage the policy does not manage). The successes within 200 steps are those of ``herd
eval --run RUN --seed S --episodes N`` (``--stochastic``: the same action noise too).

On the fork chain's phase-317 robot (‖α‖/‖1‖ 0.979) the policy reaches the handle about 15
steps after the expert does, turns it about 45 steps later, and the door then takes about 90
steps to swing open where the expert's takes 27; its failures mostly turn the handle and never
open the door, not even by step 400. Its robot arm's servos are at their torque limits much of
the time, yet with those limits tripled
(``--torque-scale 3``) the same policy opens no door at all: it has learnt to work the weak arm.

    python reference_runs/door_timeline.py RUN --stochastic
    python reference_runs/door_timeline.py RUN --alpha 1 --stochastic   # on the target robot
    python reference_runs/door_timeline.py RUN --ik-max-step 0.4        # with a faster arm

It simulates only and writes nothing, so it can run beside the live transfer.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.assembly.parameters import body_parts
from herd_core.cli import CLIError, ik_max_step_setting, parse_alpha
from herd_core.env import HerdEnv, make_env
from herd_core.evaluation import run_episode
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.runs import phase_robot, run_folder_argument
from herd_core.tasks import HORIZON
from herd_core.tasks.base import SUCCESS_STEPS
from herd_core.tasks.door import DOOR_MOVED, HANDLE_TURNED, OPEN_ANGLE

NEAR_HANDLE = 0.05   # m, palm (grasp site) to handle site
STALL_WINDOW = 60    # env steps after the door moved that StallWatch looks at (the policy's
                     # successes open it about 53 steps after it moved)
RANGE_END = 0.02     # rad: a robot arm joint this close to its range's end is at it
STILL = 0.1          # rad/s: a door turning slower than this stands still
STAGES = ("palm within 5 cm of the handle", f"handle turned (latch > {HANDLE_TURNED} rad)",
          f"door moved (> {DOOR_MOVED} rad)", f"door open (≥ {OPEN_ANGLE} rad)")


class StallWatch:
    """What holds the door between "moved" and "open": per env step of that stretch (at most
    ``window`` steps from the step the door moved), whether the robot touches the handle and
    the door panel, whether the door stands still, which robot arm joints sit at the end of
    their range (the current α's: the virtual confinement's), which ADROIT arm commands ask for
    their range's end, how far the wrist lags the command (``HerdEnv.arm_tracking``) and which
    parts of the robot (:attr:`parts`) touch the door panel."""

    def __init__(self, env: HerdEnv, window: int = STALL_WINDOW):
        m = env.model
        self.window = window
        self.handle = m.body("latch").id
        self.door = m.body("door").id
        self.robot = np.zeros(m.nbody, dtype=bool)
        asm = env.evolvable.assembly
        assert asm is not None and env.controller is not None
        part_of = {m.body(name).id: part for name, part in body_parts(asm).items()}
        self.robot[list(part_of)] = True
        self.parts = sorted(set(part_of.values()))
        self.part_index = np.full(m.nbody, -1)
        for body, part in part_of.items():
            self.part_index[body] = self.parts.index(part)
        self.joints = env.controller.arm_joint_ids
        self.qadr = env.controller.arm_qpos
        self.columns = 3 + len(self.joints) + 2 * len(env.task.arm_joints) + len(self.parts)
        self.rows: list[np.ndarray] = []

    def __call__(self, env: HerdEnv) -> None:
        m, d = env.model, env.data
        pairs = m.geom_bodyid[d.contact.geom]           # (ncon, 2)
        robot_in = self.robot[pairs]
        touched = lambda body: bool(((pairs == body) & robot_in[:, ::-1]).any())  # noqa: E731
        rng = m.jnt_range[self.joints]
        q = d.qpos[self.qadr]
        at_end = (q - rng[:, 0] < RANGE_END) | (rng[:, 1] - q < RANGE_END)
        track = env.arm_tracking()
        hinge_speed = abs(float(d.qvel[m.jnt_dofadr[m.joint("door_hinge").id]]))
        on_panel = np.zeros(len(self.parts))
        for a, b in pairs[(pairs == self.door).any(axis=1)].tolist():
            k = self.part_index[b if a == self.door else a]
            if k >= 0:
                on_panel[k] = 1.0
        self.rows.append(np.concatenate((
            [touched(self.handle), touched(self.door), hinge_speed < STILL],
            at_end, track.at_limit, np.abs(track.asked - track.reached), on_panel)))

    def take(self) -> np.ndarray:
        """The rows gathered since the last take, (steps, columns)."""
        out = np.array(self.rows) if self.rows else np.zeros((0, self.columns))
        self.rows = []
        return out


def timeline(env: HerdEnv, policy, seed: int, steps: int, rng: np.random.Generator | None,
             saturated: list[np.ndarray] | None = None,
             stall: StallWatch | None = None) -> tuple[np.ndarray, int]:
    """One episode of ``steps`` env steps (mean actions when ``rng`` is None). Returns per
    stage (:data:`STAGES`) the first step (0-based) it was reached, -1 if never, and the
    number of success steps within the task's horizon. ``saturated`` gathers, for each step
    within the horizon before the door opens, which robot arm servos were at their torque
    limit; ``stall`` watches the steps after the door moved and before it opens."""
    t = env.task
    acts = env.robot_arm_actuators
    limit = 0.99 * env.model.actuator_forcerange[acts, 1]
    first = np.full(len(STAGES), -1)
    k = 0

    def watch(env: HerdEnv) -> None:
        nonlocal k
        d = env.data
        gap = float(np.linalg.norm(d.site_xpos[t.grasp_site] - d.site_xpos[t.handle_site]))
        hinge = float(d.qpos[t.hinge_adr])
        reached = (gap < NEAR_HANDLE, float(d.qpos[t.latch_adr]) > HANDLE_TURNED,
                   hinge > DOOR_MOVED, hinge >= OPEN_ANGLE)
        for j, now in enumerate(reached):
            if now and first[j] < 0:
                first[j] = k
        if saturated is not None and k < HORIZON and first[-1] < 0:
            saturated.append(np.abs(d.actuator_force[acts]) >= limit)
        if stall is not None and 0 <= first[2] and first[-1] < 0 and k < first[2] + stall.window:
            stall(env)
        k += 1

    hits, _ = run_episode(env, policy, seed, deterministic=rng is None, rng=rng,
                          on_step=watch, steps=steps)
    return first, hits


def play(env: HerdEnv, policy, seed: int, episodes: int, steps: int, stochastic: bool,
         saturated: list[np.ndarray] | None = None, stall: StallWatch | None = None,
         stalls: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(episodes, stages) first steps and (episodes,) success within the horizon; the seeds
    and action noise are :func:`herd_core.evaluation.evaluate`'s. ``saturated``: see
    :func:`timeline`; ``stalls`` gets ``stall``'s rows of each episode."""
    firsts = np.zeros((episodes, len(STAGES)), dtype=int)
    success = np.zeros(episodes, dtype=bool)
    for i in range(episodes):
        rng = np.random.default_rng([seed, i]) if stochastic else None
        firsts[i], hits = timeline(env, policy, seed + i, steps, rng, saturated, stall)
        success[i] = hits > SUCCESS_STEPS
        if stall is not None and stalls is not None:
            stalls.append(stall.take())
    return firsts, success


def stall_summary(stalls: list[np.ndarray], firsts: np.ndarray, success: np.ndarray,
                  joints: list[str], arm: tuple[str, ...], parts: list[str]) -> list[str]:
    """The report's lines on :class:`StallWatch`'s rows: the successes beside the failures
    that moved the door and never opened it (``stuck``), share of their steps (or median)."""
    stuck = ~success & (firsts[:, 2] >= 0) & (firsts[:, 3] < 0)
    groups = [np.concatenate([stalls[i] for i in np.flatnonzero(g)]) if g.any() else None
              for g in (success, stuck)]
    lines = [f"the first {STALL_WINDOW} steps after the door moved, until it opens: successes "
             f"({int(success.sum())} episodes) / stuck failures that moved it and never opened "
             f"it ({int(stuck.sum())})"]
    n = len(joints)

    def share(col: int | slice) -> str:
        return " / ".join("–" if g is None or not len(g) else f"{np.mean(g[:, col]):.0%}"
                          for g in groups)

    def median(col: int) -> str:
        return " / ".join("–" if g is None or not len(g) else f"{np.median(g[:, col]):.3f}"
                          for g in groups)

    lines.append(f"  steps: {' / '.join('0' if g is None else str(len(g)) for g in groups)}")
    lines.append(f"  the robot touches the handle: {share(0)}; the door panel: {share(1)}; "
                 f"the door stands still (< {STILL} rad/s): {share(2)}")
    lines.append(f"  robot arm joint within {RANGE_END} rad of its range's end: " + ", ".join(
        f"{name.rsplit('_', 1)[-1]} {share(3 + j)}" for j, name in enumerate(joints)))
    lines.append("  ADROIT arm command at its range's end: " + ", ".join(
        f"{name} {share(3 + n + j)}" for j, name in enumerate(arm)))
    lines.append("  median |command − wrist| (m for slides, rad for hinges): " + ", ".join(
        f"{name} {median(3 + n + len(arm) + j)}" for j, name in enumerate(arm)))
    first_part = 3 + n + 2 * len(arm)
    touching = [j for j in range(len(parts)) if any(
        g is not None and len(g) and g[:, first_part + j].any() for g in groups)]
    lines.append("  the door panel touched by: " + (", ".join(
        f"{parts[j]} {share(first_part + j)}" for j in touching) or "nothing"))
    return lines


def _median(values: np.ndarray) -> str:
    return f"{np.median(values):.0f}" if values.size else "–"


def summary(firsts: np.ndarray, success: np.ndarray, steps: int) -> list[str]:
    """The report's lines for one player: per stage how many episodes reached it within the
    horizon and within ``steps``, and the median first step of the successes and of the
    failures that reached it; then the failures by the last stage they reached."""
    n = len(success)
    lines = [f"successes within {HORIZON} steps: {int(success.sum())} of {n}",
             f"{'stage':<34} {'by ' + str(HORIZON):>7} {'by ' + str(steps):>7}   median first "
             "step: successes / failures"]
    for j, name in enumerate(STAGES):
        at = firsts[:, j]
        got = at >= 0
        lines.append(f"{name:<34} {int((got & (at < HORIZON)).sum()):>7} {int(got.sum()):>7}   "
                     f"{_median(at[got & success])} / {_median(at[got & ~success])}")
    failed = firsts[~success]
    if failed.size:
        # the furthest stage each failure reached (the palm can turn the handle from further
        # than 5 cm, so stages need not come in order)
        reached = failed >= 0
        furthest = np.where(reached.any(axis=1),
                            len(STAGES) - np.argmax(reached[:, ::-1], axis=1), 0)
        names = ("none", "near the handle", "handle turned", "door moved",
                 f"door open, too late for {SUCCESS_STEPS + 1} success steps by {HORIZON}")
        counts = ", ".join(f"{names[k]} {int((furthest == k).sum())}"
                           for k in range(len(names)) if (furthest == k).any())
        lines.append(f"failures by the furthest stage reached within {steps} steps: {counts}")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a door run folder")
    p.add_argument("--phase", type=int, help="the policy that ended this phase, on its robot")
    p.add_argument("--alpha", help="play on this robot instead: a number a (α = a·1) or a "
                                   ".json/.npy file (a run's phases/NNNN.json)")
    p.add_argument("--episodes", type=int, default=48, help="scenes (default 48)")
    p.add_argument("--seed", type=int, default=777, help="the first scene's seed")
    p.add_argument("--steps", type=int, default=2 * HORIZON,
                   help=f"steps per episode, at least the task's {HORIZON} (default {2 * HORIZON})")
    p.add_argument("--stochastic", action="store_true", help="sample actions (default: mean)")
    p.add_argument("--torque-scale", type=float, default=1.0,
                   help="multiply the robot arm servos' torque limits by this (default 1): "
                        "whether the robot's strength is what the policy lacks")
    p.add_argument("--ik-max-step", type=float,
                   help="the robot arm controller's step limit, rad per env step (default: the "
                        "run's): whether the arm's speed is what the policy lacks")
    p.add_argument("--expert", help="the DAPG expert beside it on F(0) (default: the task's, "
                                    "when this machine has it); 'none' to leave it out")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes >= 1")
    if args.steps < HORIZON:
        p.error(f"--steps must be at least the task's horizon, {HORIZON}")
    if not (np.isfinite(args.torque_scale) and args.torque_scale > 0):
        p.error(f"--torque-scale must be a positive number, got {args.torque_scale}")
    try:
        ik_max_step = ik_max_step_setting(args.ik_max_step, args.run)
    except CLIError as e:
        p.error(str(e))
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    if cfg.get("task") != "door":
        p.error(f"{run.path} is a {cfg.get('task')} run; this follows the door's stages")
    from herd_core.transfer import load_policy

    try:
        policy, what, record = run.phase_policy(args.phase)
        alpha = phase_robot(record) if args.alpha is None else parse_alpha(args.alpha, len(
            phase_robot(record)))
    except (CLIError, ValueError) as e:
        p.error(str(e))
    expert = None
    if args.expert != "none":
        from herd_core.assets import dapg_policy_path

        path = args.expert or dapg_policy_path("door")
        if path is not None:
            try:
                expert = load_policy(path)
            except (OSError, ValueError) as e:
                p.error(str(e))
    robot = (f"phase {record['phase']}'s robot" if args.alpha is None else "F(α)")
    mode = "sampled" if args.stochastic else "mean"
    print(f"{run.path}: {what} on {robot} (‖α‖/‖1‖ {alpha_progress(alpha):.3f}), "
          f"{args.episodes} scenes (seeds {args.seed}–{args.seed + args.episodes - 1}), "
          f"{mode} actions, {args.steps} steps", flush=True)
    env = make_env("door", cfg["robot"], alpha=alpha, ik_max_step=ik_max_step)
    if args.ik_max_step is not None:
        print(f"  (the robot arm's step limit {ik_max_step:g} rad per env step; the run's is "
              f"{run.ik_max_step():g})", flush=True)
    if env.controller is None:
        p.error(f"{run.path}'s robot {cfg['robot']!r} has no robot arm to follow")
    if args.torque_scale != 1.0:
        env.model.actuator_forcerange[env.robot_arm_actuators] *= args.torque_scale
        print(f"  (the robot arm's torque limits × {args.torque_scale:g})", flush=True)
    saturated: list[np.ndarray] = []
    stalls: list[np.ndarray] = []
    stall = StallWatch(env)
    firsts, success = play(env, policy, args.seed, args.episodes, args.steps, args.stochastic,
                           saturated, stall, stalls)
    for line in summary(firsts, success, args.steps):
        print(f"  {line}", flush=True)
    names = [env.model.joint(int(j)).name for j in env.controller.arm_joint_ids]
    if saturated:
        share = np.mean(saturated, axis=0)
        print(f"  robot arm servos at their torque limit, share of the {len(saturated)} steps "
              f"before the door opens: " + ", ".join(
                  f"{n.rsplit('_', 1)[-1]} {v:.0%}" for n, v in zip(names, share, strict=True)),
              flush=True)
    for line in stall_summary(stalls, firsts, success, names, env.task.arm_joints, stall.parts):
        print(f"  {line}", flush=True)
    if expert is not None:
        print(f"the DAPG expert on F(0), the same scenes, {mode} actions:", flush=True)
        source = make_env("door", cfg["robot"], alpha=np.zeros_like(alpha))
        for line in summary(*play(source, expert, args.seed, args.episodes, args.steps,
                                  args.stochastic), args.steps):
            print(f"  {line}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
