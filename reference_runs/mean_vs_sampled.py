"""Where a door policy's mean actions fail and its sampled actions do not: the same scenes
played both ways, each episode's furthest handle turn, door swing and palm-to-handle distance,
and which parts of the robot touched the handle.

A DEPS phase ends on a deterministic evaluation (the policy's mean); NPG trains the sampled
policy. When the two part (``herd status``: "this phase, its first → last … iterations"), this
says at which stage of the task the mean policy stops. It uses a run's newest checkpoint on the
robot it is training on, or with ``--phase N`` the policy that ended phase N on that phase's
robot (``--phase 64,184,234``: each of those, one after the other). Stochastic episodes draw
their noise as :func:`herd_core.evaluation.evaluate` does. ``--by-door`` splits every count into
the scenes whose door frame stands nearer (y < 0.30 m, the middle of gymnasium's draw) and the
further ones: a policy that serves only one half of the door positions succeeds about half the
time, and under the sparse reward the half it never serves gives NPG nothing to follow. It
writes nothing, so it can run beside the live transfer.

    python reference_runs/mean_vs_sampled.py reference_runs/door_sawyer_deps_v4
    python reference_runs/mean_vs_sampled.py reference_runs/door_sawyer_deps_v6 --phase 130,184 --by-door
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from herd_core.assembly.parameters import body_parts
from herd_core.env import make_env
from herd_core.evaluation import rate_text, run_episode
from herd_core.evolution import alpha_progress
from herd_core.mujoco_warnings import route_mujoco_warnings
from herd_core.runs import phase_robot, run_folder_argument
from herd_core.tasks.base import SUCCESS_STEPS
from herd_core.tasks.door import DOOR_MOVED, HANDLE_TURNED, OPEN_ANGLE


def robot_parts(env) -> dict[int, str]:
    """Body id → robot part (:func:`herd_core.assembly.parameters.body_parts`)."""
    asm = env.evolvable.assembly
    if asm is None:
        raise ValueError("the ADROIT hand alone has no evolving parts; this reads runs on a target robot")
    return {env.model.body(name).id: part for name, part in body_parts(asm).items()}


def switch_off_contacts(env, bodies: set[int]) -> int:
    """Make the geoms of ``bodies`` collide with nothing (until the next ``set_alpha``, which
    rewrites the evolving collision fields); returns how many geoms that was."""
    m = env.model
    geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in bodies
             and (m.geom_contype[g] or m.geom_conaffinity[g])]
    m.geom_contype[geoms] = 0
    m.geom_conaffinity[geoms] = 0
    return len(geoms)


def play(env, policy, seed: int, rng: np.random.Generator | None,
         parts: dict[int, str]) -> dict:
    """One episode; its success steps, the furthest the task got and the robot parts that
    touched the handle (the latch body, whose geoms the hand grasps)."""
    task = env.task
    handle = env.model.body("latch").id
    far = {"latch": 0.0, "hinge": 0.0, "gap": np.inf, "arm_at_latch_peak": None}
    touched: set[str] = set()

    def watch(env) -> None:
        latch = float(env.data.qpos[task.latch_adr])
        if env.controller is not None and (latch > far["latch"] or far["arm_at_latch_peak"] is None):
            far["arm_at_latch_peak"] = env.arm_tracking()
        far["latch"] = max(far["latch"], latch)
        far["hinge"] = max(far["hinge"], float(env.data.qpos[task.hinge_adr]))
        far["gap"] = min(far["gap"], float(np.linalg.norm(env.data.site_xpos[task.grasp_site]
                                                          - env.data.site_xpos[task.handle_site])))
        bodies = env.model.geom_bodyid[env.data.contact.geom]   # (ncon, 2)
        for pair in bodies[(bodies == handle).any(axis=1)]:
            touched.update(parts[b] for b in pair.tolist() if b in parts)

    hits, _ = run_episode(env, policy, seed, deterministic=rng is None, rng=rng, on_step=watch)
    door_y = float(task.read_scene(env.model)["door_body_pos"][1])
    return {"hits": hits, **far, "touched": touched, "door_y": door_y}


# The middle of gymnasium-robotics' draw of the door frame's y, [0.25, 0.35] m: one fixed split,
# so that the halves of different phases (and runs) are the same scenes.
NEAR_DOOR_Y = 0.30


def outcome_lines(rows: list[dict]) -> tuple[str, str]:
    """Success and the furthest stage reached, and what touched the handle, over ``rows``."""
    hits = np.array([r["hits"] for r in rows])
    latch = np.array([r["latch"] for r in rows])
    hinge = np.array([r["hinge"] for r in rows])
    gap = np.array([r["gap"] for r in rows])
    return (f"success {rate_text(int(np.sum(hits > SUCCESS_STEPS)), len(rows))}"
            f"; handle turned in {int(np.sum(latch > HANDLE_TURNED))}, door moved in "
            f"{int(np.sum(hinge > DOOR_MOVED))}, door open in {int(np.sum(hinge >= OPEN_ANGLE))}"
            f"; closest palm–handle distance, median {100 * np.median(gap):.1f} cm",
            f"touched the handle, scenes per part: {touch_counts(rows)}")


def phase_list(text: str) -> list[int]:
    """"64,184" → [64, 184] (argparse type)."""
    try:
        phases = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"phases must be integers separated by commas, got {text!r}") from None
    if any(x < 0 for x in phases):
        raise argparse.ArgumentTypeError(f"phases are numbered from 0, got {text!r}")
    return phases


def touch_counts(rows: list[dict]) -> str:
    """"gripper base 9, thumb 7, …; the palm in 0": per part, the scenes it touched the handle in."""
    counts: dict[str, int] = {}
    for r in rows:
        for part in r["touched"]:
            counts[part] = counts.get(part, 0) + 1
    listed = sorted(((n, p) for p, n in counts.items() if p != "palm"), key=lambda x: (-x[0], x[1]))
    text = ", ".join(f"{p} {n}" for n, p in listed) or "nothing"
    return f"{text}; the palm in {counts.get('palm', 0)}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=run_folder_argument, help="a door run folder")
    p.add_argument("--phase", type=phase_list, default=[None], metavar="N[,N...]",
                   help="the policy that ended this phase, on its robot (several: each in turn)")
    p.add_argument("--by-door", action="store_true",
                   help=f"split every count into the nearer doors (y < {NEAR_DOOR_Y} m) and the further ones")
    p.add_argument("--episodes", type=int, default=24, help="scenes, each played both ways")
    p.add_argument("--seed", type=int, default=777, help="the first scene's seed")
    p.add_argument("--per-episode", action="store_true",
                   help="also one line per scene, with what the ADROIT arm command asked and where "
                        "the wrist was (HerdEnv.arm_tracking) when the latch was turned furthest")
    p.add_argument("--no-contact", action="append", default=[], metavar="PART",
                   help='what if PART ("little finger", "gripper base", ...) touched nothing: '
                        "its collisions are switched off (repeatable)")
    p.add_argument("--torque-scale", type=float, default=1.0,
                   help="multiply the robot arm servos' torque limits by this (default 1), as "
                        "door_timeline.py does: whether the robot's strength is what fails")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    if not (np.isfinite(args.torque_scale) and args.torque_scale > 0):
        p.error(f"--torque-scale must be a positive number, got {args.torque_scale}")
    route_mujoco_warnings()
    run = args.run
    cfg = run.config()
    if cfg.get("task") != "door":
        p.error(f"{run.path} is a {cfg.get('task')} run; this reads the door's handle and hinge")
    try:   # every phase asked for is checked before anything is simulated
        chosen = [run.phase_policy(phase) for phase in args.phase]
    except ValueError as e:
        p.error(str(e))
    for policy, what, record in chosen:
        report(run, cfg["robot"], policy, what, record, args, p)
    return 0


def report(run, robot: str, policy, what: str, record: dict, args: argparse.Namespace,
           p: argparse.ArgumentParser) -> None:
    """Both ways of playing one policy on its phase's robot, as :func:`main` prints them."""
    alpha, where = phase_robot(record), f"phase {record['phase']}'s robot"
    env = make_env("door", robot, alpha=alpha, ik_max_step=run.ik_max_step())
    parts = robot_parts(env)
    if args.torque_scale != 1.0:
        env.model.actuator_forcerange[env.robot_arm_actuators] *= args.torque_scale
        what += f", the robot arm's torque limits × {args.torque_scale:g}"
    unknown = sorted(set(args.no_contact) - set(parts.values()))
    if unknown:
        p.error(f"--no-contact: no part {', '.join(map(repr, unknown))} on this robot; parts: "
                f"{', '.join(sorted(set(parts.values())))}")
    switched_off = switch_off_contacts(env, {b for b, part in parts.items() if part in args.no_contact})
    if args.no_contact:
        what += f", with the collisions of {', '.join(args.no_contact)} switched off ({switched_off} geoms)"
    print(f"{run.path}: {what} on {where} (‖α‖/‖1‖ {alpha_progress(alpha):.3f}),"
          f" scenes {args.seed}–{args.seed + args.episodes - 1}")
    for name in ("mean", "sampled"):
        rows = [play(env, policy, args.seed + i,
                     None if name == "mean" else np.random.default_rng([args.seed, i]), parts)
                for i in range(args.episodes)]
        groups = [("", rows)]
        if args.by_door:
            near = [r for r in rows if r["door_y"] < NEAR_DOOR_Y]
            far = [r for r in rows if r["door_y"] >= NEAR_DOOR_Y]
            groups = [(f"nearer doors ({len(near)}): ", near), (f"further doors ({len(far)}): ", far)]
        for i, (label, group) in enumerate(groups):
            if not group:
                print(f"{name + ' actions:' if i == 0 else '':>16} {label}no scenes")
                continue
            outcome, touched = outcome_lines(group)
            print(f"{name + ' actions:' if i == 0 else '':>16} {label}{outcome}")
            print(f"{'':>16} {touched}")
        if args.per_episode:
            joints = env.task.arm_joints
            for i, r in enumerate(rows):
                arm = r["arm_at_latch_peak"]
                print(f"          scene {args.seed + i}: door y {r['door_y']:.3f} m, latch "
                      f"{r['latch']:.2f} rad, hinge {r['hinge']:.2f} rad, closest "
                      f"{100 * r['gap']:.1f} cm, {r['hits']} success steps; touched by "
                      f"{', '.join(sorted(r['touched'])) or 'nothing'}" + ("" if arm is None else
                      "; at the latch's peak the arm asked / reached " + ", ".join(
                          f"{j} {a:+.2f} / {b:+.2f}"
                          for j, a, b in zip(joints, arm.asked, arm.reached, strict=True))))


if __name__ == "__main__":
    sys.exit(main())
