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

It simulates only and writes nothing, so it can run beside the live transfer.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.cli import CLIError, parse_alpha
from herd_core.env import HerdEnv, make_env
from herd_core.evaluation import run_episode
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.runs import phase_robot, run_folder_argument
from herd_core.tasks import HORIZON
from herd_core.tasks.base import SUCCESS_STEPS
from herd_core.tasks.door import DOOR_MOVED, HANDLE_TURNED, OPEN_ANGLE

NEAR_HANDLE = 0.05   # m, palm (grasp site) to handle site
STAGES = ("palm within 5 cm of the handle", f"handle turned (latch > {HANDLE_TURNED} rad)",
          f"door moved (> {DOOR_MOVED} rad)", f"door open (≥ {OPEN_ANGLE} rad)")


def timeline(env: HerdEnv, policy, seed: int, steps: int, rng: np.random.Generator | None,
             saturated: list[np.ndarray] | None = None) -> tuple[np.ndarray, int]:
    """One episode of ``steps`` env steps (mean actions when ``rng`` is None). Returns per
    stage (:data:`STAGES`) the first step (0-based) it was reached, -1 if never, and the
    number of success steps within the task's horizon. ``saturated`` gathers, for each step
    within the horizon before the door opens, which robot arm servos were at their torque
    limit."""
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
        k += 1

    hits, _ = run_episode(env, policy, seed, deterministic=rng is None, rng=rng,
                          on_step=watch, steps=steps)
    return first, hits


def play(env: HerdEnv, policy, seed: int, episodes: int, steps: int, stochastic: bool,
         saturated: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(episodes, stages) first steps and (episodes,) success within the horizon; the seeds
    and action noise are :func:`herd_core.evaluation.evaluate`'s. ``saturated``: see
    :func:`timeline`."""
    firsts = np.zeros((episodes, len(STAGES)), dtype=int)
    success = np.zeros(episodes, dtype=bool)
    for i in range(episodes):
        rng = np.random.default_rng([seed, i]) if stochastic else None
        firsts[i], hits = timeline(env, policy, seed + i, steps, rng, saturated)
        success[i] = hits > SUCCESS_STEPS
    return firsts, success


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
    p.add_argument("--expert", help="the DAPG expert beside it on F(0) (default: the task's, "
                                    "when this machine has it); 'none' to leave it out")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes >= 1")
    if args.steps < HORIZON:
        p.error(f"--steps must be at least the task's horizon, {HORIZON}")
    if not (np.isfinite(args.torque_scale) and args.torque_scale > 0):
        p.error(f"--torque-scale must be a positive number, got {args.torque_scale}")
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
    env = make_env("door", cfg["robot"], alpha=alpha, ik_max_step=run.ik_max_step())
    if env.controller is None:
        p.error(f"{run.path}'s robot {cfg['robot']!r} has no robot arm to follow")
    if args.torque_scale != 1.0:
        env.model.actuator_forcerange[env.robot_arm_actuators] *= args.torque_scale
        print(f"  (the robot arm's torque limits × {args.torque_scale:g})", flush=True)
    saturated: list[np.ndarray] = []
    for line in summary(*play(env, policy, args.seed, args.episodes, args.steps,
                              args.stochastic, saturated), args.steps):
        print(f"  {line}", flush=True)
    if saturated:
        share = np.mean(saturated, axis=0)
        names = [env.model.joint(int(j)).name for j in env.controller.arm_joint_ids]
        print(f"  robot arm servos at their torque limit, share of the {len(saturated)} steps "
              f"before the door opens: " + ", ".join(
                  f"{n.rsplit('_', 1)[-1]} {v:.0%}" for n, v in zip(names, share, strict=True)),
              flush=True)
    if expert is not None:
        print(f"the DAPG expert on F(0), the same scenes, {mode} actions:", flush=True)
        source = make_env("door", cfg["robot"], alpha=np.zeros_like(alpha))
        for line in summary(*play(source, expert, args.seed, args.episodes, args.steps,
                                  args.stochastic), args.steps):
            print(f"  {line}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
