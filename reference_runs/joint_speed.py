"""How fast each robot arm joint turns on its own at F(α), driven the way the arm controller
drives it: every env step its servo is sent to the joint's current position plus a constant
lead (the controller's DLS step, ≤ ``ik_max_step`` in norm), the other arm joints held where
they started.

The servos are PD (gain kp, damping kv = kp/10) and clipped to the robot's torque limits, so a
lead Δ settles at a speed of about 10·Δ rad/s, and the torque limit over the joint's inertia
(mostly robosuite's armature) caps how soon it gets there. It prints per joint and lead the
speed after 0.1, 0.2 and 0.5 s and the env steps to turn ``--angle`` rad. On door → Sawyer at
α = 1 the wrist roll (right_j6: armature 0.714 kg·m², 9 N·m) needs 58 steps to turn 2 rad even
with a lead of 1 rad; the DAPG expert on F(0) has the handle turned 5 steps after its palm
reaches it (``door_timeline.py``).

    python reference_runs/joint_speed.py --alpha 1 --lead 0.1,0.4,1

It simulates only; it reads and writes no run folder.
"""

from __future__ import annotations

import argparse
import sys

import mujoco
import numpy as np

from herd_core.assembly.build import ROBOTS
from herd_core.cli import CLIError, parse_alpha
from herd_core.env import HerdEnv, make_env
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.tasks import FRAME_SKIP

STEPS = 100   # env steps per trial (1 s)


def joint_trial(env: HerdEnv, joint: int, lead: float, seed: int = 0) -> np.ndarray:
    """The speed (rad/s) of the arm joint at index ``joint`` after each of :data:`STEPS` env
    steps, its servo led by ``lead`` rad, the others held at their start."""
    if env.controller is None:
        raise ValueError("the ADROIT hand alone has no robot arm")
    acts = env.robot_arm_actuators
    m, d = env.model, env.data
    qadr, dadr = env.controller.arm_qpos, env.controller.arm_dofs
    env.reset(seed=seed)
    hold = d.qpos[qadr].copy()
    speed = np.empty(STEPS)
    for k in range(STEPS):
        target = hold.copy()
        target[joint] = d.qpos[qadr[joint]] + lead
        d.ctrl[acts] = target
        mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        speed[k] = d.qvel[dadr[joint]]
    return speed


def steps_to_turn(speed: np.ndarray, angle: float, dt: float) -> int:
    """Env steps until the integrated speed first reaches ``angle``; -1 if it never does."""
    turned = np.cumsum(np.abs(speed)) * dt
    hit = np.flatnonzero(turned >= angle)
    return int(hit[0]) + 1 if hit.size else -1


def _leads(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lead takes comma-separated numbers, got {text!r}") from None
    if not values or not all(0 < v <= 10 for v in values):
        raise argparse.ArgumentTypeError(f"--lead values must lie in (0, 10] rad, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--task", default="door", help="door | hammer | relocate (default door)")
    p.add_argument("--robot", default="sawyer", choices=ROBOTS)
    p.add_argument("--alpha", action="append",
                   help="a robot: a number a (α = a·1) or a .json/.npy file (a run's "
                        "phases/NNNN.json); repeat for several (default 1)")
    p.add_argument("--lead", type=_leads, default=[0.1, 0.4, 1.0],
                   help="comma-separated servo leads, rad (default 0.1,0.4,1)")
    p.add_argument("--angle", type=float, default=2.0, help="the turn to time, rad (default 2)")
    args = p.parse_args(argv)
    if not 0 < args.angle <= 10:
        p.error("--angle must lie in (0, 10] rad")
    route_mujoco_warnings()
    from herd_core.tasks import make_task
    from herd_core.transfer import alpha_dim

    try:
        make_task(args.task)
        alphas = [parse_alpha(a, alpha_dim(args.task, args.robot)) for a in (args.alpha or ["1"])]
    except (CLIError, ValueError) as e:
        p.error(str(e))
    for alpha in alphas:
        env = make_env(args.task, args.robot, alpha=alpha)
        m = env.model
        dt = float(m.opt.timestep) * FRAME_SKIP
        print(f"{args.task} → {args.robot} at ‖α‖/‖1‖ {alpha_progress(alpha):.3f}: each arm joint "
              f"alone, speed after 0.1 / 0.2 / 0.5 s and steps to turn {args.angle:g} rad", flush=True)
        acts = env.robot_arm_actuators
        if env.controller is None:
            p.error(f"{args.robot} has no robot arm")
        for j, (jid, act) in enumerate(zip(env.controller.arm_joint_ids, acts, strict=True)):
            dof = m.jnt_dofadr[jid]
            lo, hi = m.jnt_range[jid]
            print(f"  {m.joint(int(jid)).name}: armature {m.dof_armature[dof]:.3f} kg·m², torque "
                  f"limit {m.actuator_forcerange[act, 1]:.1f} N·m, range [{lo:+.2f}, {hi:+.2f}] "
                  "rad (a joint that meets its range's end stops there)", flush=True)
            for lead in args.lead:
                s = np.abs(joint_trial(env, j, lead))
                n = steps_to_turn(s, args.angle, dt)
                print(f"    lead {lead:g} rad: {s[9]:.2f} / {s[19]:.2f} / {s[49]:.2f} rad/s, "
                      f"{n if n > 0 else f'> {STEPS}'} steps", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
