"""How fast an evolved robot's arm follows the commands that the source robot's arm follows:
the robot's dynamics alone, with no policy adapting to them.

A policy (by default the task's DAPG expert) plays ``--episodes`` scenes on F(0) with mean
actions; its action sequences are then replayed open loop on each robot F(α) given, and the
wrist's ADROIT arm coordinates (``HerdEnv.arm_tracking().reached``: where the robot has put the
wrist, in the ADROIT arm's own joint coordinates) are set beside F(0)'s, over the first
``--steps`` steps. Per arm coordinate it prints the peak speed (the 95th percentile of
|Δq|/Δt), the lag (the delay τ, in env steps, that brings the robot's path closest to F(0)'s)
and the RMS deviation from F(0)'s path. Open loop, the replayed episodes do not do the task
(the door is not where the commands expect the hand), so only the arm's motion is compared,
mostly before the hand reaches the handle.

It answers whether a target robot can still move the way the source robot's policy expects:
on door → Sawyer the DAPG expert rolls the wrist (ARRz) by about 2 rad within 0.4 s, which
the Sawyer at α = 1, with robosuite's armature and 9 N·m wrist torque limits, cannot.

    python reference_runs/arm_response.py --alpha 0.5 --alpha 0.9 --alpha 1 --ik-max-step 0.25,1
    python reference_runs/arm_response.py --alpha reference_runs/RUN/phases/0303.json

It simulates only; it reads and writes no run folder.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from herd_core.assembly.build import ROBOTS
from herd_core.cli import CLIError, parse_alpha
from herd_core.control import check_ik_max_step
from herd_core.env import make_env
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.tasks import FRAME_SKIP, HORIZON

MAX_LAG = 40   # env steps (0.4 s): a longer delay is reported as "> 40"


@dataclass(frozen=True)
class Response:
    """One robot's replay of the source's action sequences: per arm coordinate."""
    speed: np.ndarray       # 95th percentile of |Δq|/Δt over the first steps (m/s or rad/s)
    lag: np.ndarray         # delay in env steps that best matches the source's path; -1: > MAX_LAG
    rms: np.ndarray         # RMS of reached − the source's reached


def play(env, seed: int, policy=None, actions: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """One episode: ``actions`` replayed, or else the policy's mean actions. Returns the
    actions (T, act_dim) and the arm coordinates reached after each step (T, n_arm)."""
    obs, _ = env.reset(seed=seed)
    acts, reached = [], []
    for t in range(HORIZON if actions is None else len(actions)):
        if actions is not None:
            a = actions[t]
        elif policy is not None:
            a = policy.act(obs, deterministic=True)
        else:
            raise ValueError("play needs a policy or actions to replay")
        acts.append(np.asarray(a, dtype=np.float64))
        obs, _, _, _, _ = env.step(a)
        reached.append(env.arm_tracking().reached.copy())
    return np.array(acts), np.array(reached)


def lag_steps(path: np.ndarray, reference: np.ndarray, max_lag: int = MAX_LAG) -> int:
    """The delay τ ≥ 0 minimising RMS(path[t + τ] − reference[t]); -1 when that is max_lag."""
    n = len(reference)
    best, best_err = 0, np.inf
    for tau in range(min(max_lag, n - 1) + 1):
        err = float(np.mean((path[tau:] - reference[: n - tau]) ** 2))
        if err < best_err:
            best, best_err = tau, err
    return -1 if best == max_lag else best


def response(paths: list[np.ndarray], references: list[np.ndarray], steps: int,
             dt: float) -> Response:
    """Per arm coordinate, pooled over the episodes' first ``steps`` steps."""
    k = paths[0].shape[1]
    speed = np.percentile(np.concatenate([np.abs(np.diff(p[:steps], axis=0)) for p in paths]),
                          95, axis=0) / dt
    lag = np.empty(k, dtype=int)
    for j in range(k):
        # the median over episodes of each episode's own best delay
        taus = [MAX_LAG if t < 0 else t for t in
                (lag_steps(p[:steps, j], r[:steps, j]) for p, r in zip(paths, references, strict=True))]
        tau = int(np.median(taus))
        lag[j] = -1 if tau >= MAX_LAG else tau
    rms = np.sqrt(np.mean(np.concatenate([(p[:steps] - r[:steps]) ** 2
                                          for p, r in zip(paths, references, strict=True)]), axis=0))
    return Response(speed=speed, lag=lag, rms=rms)


def report(task: str, robot: str, policy, alphas: list[np.ndarray], ik_steps: list[float],
           episodes: int, steps: int, seed: int) -> list[str]:
    """The report's lines (see the module docstring)."""
    source = make_env(task, robot)
    names = source.task.arm_joints
    dt = float(source.model.opt.timestep) * FRAME_SKIP
    actions, refs = [], []
    for i in range(episodes):
        a, path = play(source, seed + i, policy=policy)
        actions.append(a)
        refs.append(path)
    unit = ["m/s" if n.startswith("ART") else "rad/s" for n in names]
    base = response(refs, refs, steps, dt)
    lines = [f"{task} → {robot}: {episodes} scenes (seeds {seed}–{seed + episodes - 1}) of the "
             f"policy's mean actions on F(0), replayed open loop; first {steps} steps "
             f"({steps * dt:.2f} s)",
             "  F(0): peak speed " + ", ".join(f"{n} {v:.2f} {u}" for n, v, u in
                                               zip(names, base.speed, unit, strict=True))]
    for alpha in alphas:
        for ik in ik_steps:
            env = make_env(task, robot, alpha=alpha, ik_max_step=ik)
            paths = [play(env, seed + i, actions=a)[1] for i, a in enumerate(actions)]
            r = response(paths, refs, steps, dt)
            lines.append(f"  ‖α‖/‖1‖ {alpha_progress(alpha):.3f} (α from {alpha.min():.2f} to "
                         f"{alpha.max():.2f}), arm step limit {ik:g}:")
            for j, n in enumerate(names):
                ratio = r.speed[j] / base.speed[j] if base.speed[j] > 0 else float("nan")
                lag = f"> {MAX_LAG}" if r.lag[j] < 0 else str(r.lag[j])
                lines.append(f"    {n}: peak speed {r.speed[j]:.2f} {unit[j]} ({ratio:.0%} of "
                             f"F(0)'s), lag {lag} steps, RMS from F(0)'s path {r.rms[j]:.3f}")
    return lines


def _floats(text: str) -> list[float]:
    try:
        return [check_ik_max_step(float(v)) for v in text.split(",") if v.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--task", default="door", help="door | hammer | relocate (default door)")
    p.add_argument("--robot", default="sawyer", choices=ROBOTS)
    p.add_argument("--policy", help="DAPG pickle or herd .npz (default: the task's DAPG expert)")
    p.add_argument("--alpha", action="append",
                   help="a robot: a number a (α = a·1) or a .json/.npy file (a run's "
                        "phases/NNNN.json); repeat for several (default 1)")
    p.add_argument("--ik-max-step", type=_floats, default=[0.25],
                   help="comma-separated arm step limits (default 0.25)")
    p.add_argument("--episodes", type=int, default=4, help="scenes (default 4)")
    p.add_argument("--steps", type=int, default=60, help="steps compared (default 60)")
    p.add_argument("--seed", type=int, default=800, help="the first scene's seed")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes >= 1")
    if not 2 <= args.steps <= HORIZON:
        p.error(f"--steps must lie in [2, {HORIZON}]")
    if not args.ik_max_step:
        p.error("--ik-max-step needs at least one value")
    route_mujoco_warnings()
    from herd_core.tasks import make_task
    from herd_core.transfer import alpha_dim, load_policy

    try:
        make_task(args.task)
        dim = alpha_dim(args.task, args.robot)
        alphas = [parse_alpha(a, dim) for a in (args.alpha or ["1"])]
    except (CLIError, ValueError) as e:
        p.error(str(e))
    if args.policy is None:
        from herd_core.assets import dapg_policy_path

        path = dapg_policy_path(args.task)
        if path is None:
            p.error(f"no DAPG expert for {args.task} on this machine: give --policy")
    else:
        path = args.policy
    try:
        policy = load_policy(path)
    except (OSError, ValueError) as e:
        p.error(str(e))   # load_policy names the file
    for line in report(args.task, args.robot, policy, alphas, args.ik_max_step,
                       args.episodes, args.steps, args.seed):
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
