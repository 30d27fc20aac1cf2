"""How far the door can swing open before it meets the robot arm, robot by robot.

``arm_length`` brings the robot base forward as the ADROIT forearm shrinks (0.396 m on door →
Sawyer), so that at the home posture the wrist stays where the ADROIT arm holds it. The door
opens toward the robot, about a hinge on its far side, and the success angle is 1.35 rad. This
plays no policy: per robot F(α) and scene it holds the robot arm at its home posture (where the
virtual confinement centres it), turns the door hinge from 0 in steps of ``STEP`` rad and
reports the first angle at which a door geom touches a robot arm geom, with the links touched,
and where the robot base stands (inside the table's footprint or not; placement criterion 5).

With the first placement of door → Sawyer (base at (−0.2, −0.7, 0.112) m, yaw 90°) the door met
the Sawyer's shoulder links (right_l1, right_l2) short of the success angle in 3 of 48 scenes at
‖α‖/‖1‖ 0.5, 25 at 0.6 and all 48 from 0.8 on (0.57–0.82 rad at α = 1), and from 0.52 on the
base stood inside the table's footprint; a policy could move the arm out of the way, but it
cannot see the arm (the observation holds the wrist, not the robot's joints). That made the
placement check its criteria at α = 1 (herd_core.assembly.placement, criterion 6); with the
base it found, (0.8, −0.8, 0.112) m, yaw 180°, the door swings clear at every α.

    python reference_runs/door_sweep.py --alpha 0 --alpha 0.5 --alpha 1

It simulates only (kinematics and collision detection) and reads no run.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import mujoco
import numpy as np

from herd_core.assembly.build import ROBOT_BASE
from herd_core.assembly.placement import inside_table_footprint
from herd_core.cli import CLIError, parse_alpha
from herd_core.env import HerdEnv, make_env
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.tasks.door import OPEN_ANGLE

STEP = 0.01          # rad between the hinge angles checked
FULLY_OPEN = 1.6     # rad: the sweep checked, a little past a door standing square (π/2)


@dataclass(frozen=True)
class Sweep:
    """One scene: the first hinge angle (rad) at which the door touches the robot arm (None
    if it swings to :data:`FULLY_OPEN` clear) and the robot bodies it touches there."""

    angle: float | None
    links: tuple[str, ...]


def door_sweep(env: HerdEnv, seed: int) -> Sweep:
    """The door of scene ``seed`` swung open with the robot arm at its home posture."""
    asm = env.evolvable.assembly
    if asm is None:
        raise ValueError("the ADROIT hand alone has no robot arm for the door to meet")
    m, d = env.model, env.data
    door = m.body("door").id
    robot = np.zeros(m.nbody, dtype=bool)
    robot[[m.body(name).id for name in asm.arm.bodies]] = True
    env.reset(seed=seed)
    start = d.qpos.copy()
    for angle in np.arange(0.0, FULLY_OPEN + STEP / 2, STEP):
        d.qpos[:] = start
        d.qpos[env.task.hinge_adr] = angle
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        pairs = m.geom_bodyid[d.contact.geom[:d.ncon]]
        hit = (pairs == door) & robot[pairs[:, ::-1]]
        if hit.any():
            links = sorted({m.body(int(b)).name for b in pairs[:, ::-1][hit]})
            return Sweep(float(round(angle, 6)), tuple(links))
    return Sweep(None, ())


def report(env: HerdEnv, seeds: range) -> list[str]:
    """The lines for one robot: where its base stands, and the sweep over ``seeds``."""
    sweeps = [door_sweep(env, s) for s in seeds]   # (their kinematics place the base too)
    base = env.data.xpos[env.model.body(ROBOT_BASE).id]
    where = "inside" if inside_table_footprint(base) else "outside"
    hits = np.array([s.angle for s in sweeps if s.angle is not None])
    lines = [f"robot base at ({base[0]:+.3f}, {base[1]:+.3f}, {base[2]:+.3f}) m, {where} the "
             "table's footprint"]
    if not hits.size:
        lines.append(f"the door swings to {FULLY_OPEN} rad without touching the robot arm in "
                     f"all {len(sweeps)} scenes")
        return lines
    links: dict[str, int] = {}
    for s in sweeps:
        for link in s.links:
            links[link] = links.get(link, 0) + 1
    lines.append(f"the door touches the robot arm (at its home posture) in {hits.size} of "
                 f"{len(sweeps)} scenes, {int((hits < OPEN_ANGLE).sum())} of them short of the "
                 f"success angle {OPEN_ANGLE} rad; first touch at {hits.min():.2f} / "
                 f"{np.median(hits):.2f} / {hits.max():.2f} rad (min / median / max)")
    lines.append("links touched first: " + ", ".join(
        f"{name} {n}" for name, n in sorted(links.items(), key=lambda x: (-x[1], x[0]))))
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--robot", default="sawyer", help="the target robot (default sawyer)")
    p.add_argument("--alpha", action="append",
                   help="a robot: a number a (α = a·1) or a .json/.npy file (a run's "
                        "phases/NNNN.json); repeat for several (default 0 and 1)")
    p.add_argument("--scenes", type=int, default=48, help="scenes per robot (default 48)")
    p.add_argument("--seed", type=int, default=777, help="the first scene's seed (default 777)")
    args = p.parse_args(argv)
    if args.scenes < 1:
        p.error("--scenes >= 1")
    route_mujoco_warnings()
    from herd_core.transfer import alpha_dim

    try:
        alphas = [parse_alpha(a, alpha_dim("door", args.robot))
                  for a in (args.alpha or ["0", "1"])]
    except (CLIError, ValueError) as e:
        p.error(str(e))
    seeds = range(args.seed, args.seed + args.scenes)
    env = make_env("door", args.robot)
    for alpha in alphas:
        env.set_alpha(alpha)
        print(f"door → {args.robot} at ‖α‖/‖1‖ {alpha_progress(alpha):.3f}, scenes "
              f"{seeds.start}–{seeds.stop - 1}:", flush=True)
        for line in report(env, seeds):
            print(f"  {line}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
