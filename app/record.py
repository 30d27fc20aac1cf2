"""Offline teaching scenes: ``.viser`` recordings and standalone HTML pages of an evolution.

``record(...)`` (``herd record``; ``python -m app.record --help``) builds the explorer's scene
of one task × robot on a private viser server that no browser ever connects to, animates it,
and saves what viser's scene serializer captured:

* ``kind="sweep"``: the robot morphs from the source (α = 0) to the target (α = 1) along the
  diagonal α = a·1, in its home posture (kinematics only, no physics), with an α label;
* ``kind="replay"``: a policy runs one episode at a fixed α (the physics of that robot);
* ``kind="demo"``: a retargeted visual demonstration (``herd_core.demos.retarget``) played
  state by state at its own frame rate on the ADROIT hand, with the human's hand joints as red
  spheres when the source demonstration is given too.

``STEM.viser`` plays in viser's client (``viser-build-client --out-dir DIR`` copies it, then
open ``DIR/index.html?playbackPath=STEM.viser`` from any static file server), ``STEM.html``
embeds the same recording in a single page that opens from disk with no Python and no
network. Meshes are decimated (``max_faces`` per mesh) so that a recording stays small.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

from app.camera import aim_initial_camera
from app.morph import MeshMorph, collision_standins, rigid_mesh_geoms, summarize
from app.scene import MujocoScene, SceneConfig

KINDS = ("sweep", "replay", "demo")


@dataclass(frozen=True)
class Recording:
    viser_path: Path
    html_path: Path | None
    frames: int
    duration: float


def _alpha_text(space, alpha: np.ndarray) -> str:
    if np.all(alpha == alpha[0]):
        return f"α = {alpha[0]:.2f}·1"
    progress = summarize(space, alpha, top=0).progress
    return f"‖α‖/‖1‖ = {progress:.2f} (α from {alpha.min():.2f} to {alpha.max():.2f})"


def record(task: str = "door", robot: str = "sawyer", out_dir: str | Path = "static_scenes", *,
           kind: str = "sweep", frames: int = 30, fps: float = 10.0, hold: float = 1.0,
           policy: str | Path | None = None, alpha: float | Sequence[float] | np.ndarray = 0.0,
           seed: int = 0, steps: int = 200, every: int = 2, max_faces: int | None = 1000,
           stem: str | None = None, html: bool = True, demo: str | Path | None = None,
           visual_demo: str | Path | None = None) -> Recording:
    """Write ``STEM.viser`` (and ``STEM.html``) into ``out_dir``; returns their paths.

    Sweep: ``frames`` robots from α = 0 to 1 shown at ``fps``, the last held ``hold`` s.
    Replay: ``steps`` env steps of ``policy`` on F(α) from scene seed ``seed``, every
    ``every``-th step recorded, played in real time; ``alpha`` is a number a (α = a·1) or D
    numbers in [0, 1] (a DEPS phase's robot). Demo: every ``every``-th state of the
    retargeted demonstration ``demo`` (.npz), at the demonstration's fps; ``visual_demo`` (its
    source sequence) adds the human joints.
    """
    import herd_core
    from app.replay import check_policy_fits, load_policy_file

    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; valid: {', '.join(KINDS)}")
    if kind == "replay" and policy is None:
        raise ValueError("a replay recording needs a policy file")
    # checked before anything is written: a bad value must not replace a good recording
    if kind == "sweep" and frames < 2:
        raise ValueError(f"a sweep needs frames >= 2 (α = 0 and α = 1), got {frames}")
    if not (math.isfinite(fps) and fps > 0) or not (math.isfinite(hold) and hold >= 0):
        raise ValueError(f"need fps > 0 and hold >= 0, got fps {fps}, hold {hold}")
    if steps < 1 or every < 1:
        raise ValueError(f"need steps >= 1 and every >= 1, got steps {steps}, every {every}")
    if max_faces is not None and max_faces < 1:
        raise ValueError(f"max_faces must be at least 1 (None keeps every face), got {max_faces}")
    states = human = None
    if kind == "demo":
        if demo is None:
            raise ValueError("a demo recording needs a retargeted demonstration (.npz)")
        from herd_core.demos.retarget import RetargetResult

        states = RetargetResult.load(demo)
        if "@" not in task:   # the scene is the one the demonstration was retargeted into
            task = f"ycb:{states.object_name}@{demo}"
        if visual_demo is not None:
            from herd_core.demos.visual import load_visual_demo

            source = load_visual_demo(visual_demo)
            if source.length != states.length:
                raise ValueError(f"{visual_demo} has {source.length} frames, the retargeted "
                                 f"demonstration {states.length}")
            w = states.world_from_frame
            human = source.hand_joints @ w[:3, :3].T + w[:3, 3]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # a YCB task name carries its demonstration file: name recordings by the object
    stem = stem or f"{kind}_{task.split('@')[0].replace(':', '_')}_{robot}"
    env = herd_core.make_env(task, robot, seed=seed)
    loaded = None
    robot_text = ""
    if kind == "replay":
        loaded = load_policy_file(policy)  # type: ignore[arg-type]
        check_policy_fits(loaded, env.task.obs_dim, env.task.act_dim,
                          task)
        env.set_alpha(alpha)   # the space validates it: a scalar is the diagonal
        robot_text = _alpha_text(env.space, env.alpha)
    obs, _ = env.reset(seed=seed)
    model, data = env.model, env.data
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        morph = MeshMorph(model, env.space)
        scene = MujocoScene(server, model, SceneConfig(max_mesh_faces=max_faces),
                            exclude=collision_standins(model),
                            rigid_meshes=rigid_mesh_geoms(model, env.space,
                                                          morph.scaled_geoms))
        look_at = aim_initial_camera(server, env)
        label = server.scene.add_label("/caption", "", position=tuple(look_at + [0.0, 0.0, 0.25]),
                                       font_screen_scale=1.2, anchor="bottom-center")

        def show(text: str) -> None:
            scene.update(data)
            scene.refresh_shapes(model, morph.scale(model))
            label.text = text

        show(f"{robot}: α = 0 (ADROIT)" if kind == "sweep" else
             f"{robot}, {robot_text}: {Path(str(policy)).name}" if kind == "replay" else
             f"retargeted demonstration: {Path(str(demo)).name}")
        # Two serializers: serialize() may run once and as_html() calls it.
        sers = [server.get_scene_serializer() for _ in range(2 if html else 1)]
        n = 0
        if kind == "sweep":
            dt = 1.0 / fps
            for k in range(frames):
                a = k / max(frames - 1, 1)
                env.set_alpha(np.full(env.space.dim, a))  # mj_forward included
                show(f"{robot}: α = {a:.2f}·1" + (" (target)" if k == frames - 1 else ""))
                for s in sers:
                    s.insert_sleep(dt if k < frames - 1 else hold)
                n += 1
        elif kind == "demo":
            assert states is not None
            dt = every / states.fps
            joints = None
            if human is not None:
                joints = server.scene.add_batched_meshes_simple(
                    "/human_joints", *_sphere(0.006), batched_positions=human[0],
                    batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (human.shape[1], 1)),
                    batched_colors=(220, 40, 40))
            for t in range(0, states.length, every):
                env.reset(seed=seed, options={"start": {
                    "hand_qpos": states.hand_qpos[t], "object_pose": states.object_pose[t]}})
                if joints is not None and human is not None:
                    joints.batched_positions = human[t]
                show(f"retargeted demonstration: frame {t + 1} / {states.length}, keypoint "
                     f"error {states.keypoint_error_mm[t]:.1f} mm")
                for s in sers:
                    s.insert_sleep(dt)
                n += 1
        else:
            dt = every * model.opt.timestep * _frame_skip()
            rng = np.random.default_rng([seed, 0])
            hits = 0
            for t in range(steps):
                obs, _, term, trunc, info = env.step(loaded.act(obs, True, rng))  # type: ignore[union-attr]
                hits += int(info["success"])
                if t % every == every - 1:
                    show(f"{robot}, {robot_text}: step {t + 1}, success steps {hits}")
                    for s in sers:
                        s.insert_sleep(dt)
                    n += 1
                if term or trunc:
                    break
        viser_path = out / f"{stem}.viser"
        viser_path.write_bytes(sers[0].serialize())
        html_path = None
        if html:
            html_path = out / f"{stem}.html"
            html_path.write_text(sers[1].as_html(), encoding="utf-8")
        duration = (frames - 1) / fps + hold if kind == "sweep" else n * dt
        return Recording(viser_path, html_path, n, float(duration))
    finally:
        server.stop()
        env.close()


def _sphere(radius: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32)


def _frame_skip() -> int:
    from herd_core.tasks import FRAME_SKIP

    return int(FRAME_SKIP)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="door")
    p.add_argument("--robot", default="sawyer")
    p.add_argument("--kind", choices=KINDS, default="sweep")
    p.add_argument("--out", type=Path, default=Path("static_scenes"), help="output folder")
    p.add_argument("--stem", default=None, help="file name without suffix")
    p.add_argument("--frames", type=int, default=30, help="sweep: robots from α=0 to 1")
    p.add_argument("--fps", type=float, default=10.0, help="sweep: robots per second")
    p.add_argument("--policy", type=Path, default=None, help="replay: policy file")
    p.add_argument("--alpha", default="0",
                   help="replay: the robot, a number a (α = a·1) or a .json/.npy file "
                        "(e.g. a transfer run's phases/NNNN.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=200, help="replay: env steps")
    p.add_argument("--every", type=int, default=2,
                   help="replay: record every n-th step; demo: every n-th frame")
    p.add_argument("--demo", type=Path, default=None,
                   help="demo: the retargeted demonstration (.npz; task ycb:<object>@FILE)")
    p.add_argument("--visual-demo", type=Path, default=None,
                   help="demo: its source sequence, to show the human's hand joints")
    p.add_argument("--max-faces", type=int, default=1000,
                   help="decimate meshes above this many faces (0: keep all)")
    p.add_argument("--no-html", action="store_true", help="write only the .viser file")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="herd record",
                                description=(__doc__ or "").split("\n\n")[0])
    add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from herd_core.cli import parse_alpha
    from herd_core.transfer import alpha_dim

    alpha: float | np.ndarray = 0.0
    if args.kind == "replay":
        alpha = parse_alpha(args.alpha, alpha_dim(args.task, args.robot))
    rec = record(args.task, args.robot, args.out, kind=args.kind, frames=args.frames,
                 fps=args.fps, policy=args.policy, alpha=alpha, seed=args.seed,
                 steps=args.steps, every=args.every,
                 max_faces=None if args.max_faces == 0 else args.max_faces,
                 stem=args.stem, html=not args.no_html, demo=args.demo,
                 visual_demo=args.visual_demo)
    for p in (rec.viser_path, rec.html_path):
        if p is not None:
            print(f"wrote {p} ({p.stat().st_size / 1e3:.0f} kB)")
    print(f"{rec.frames} frames, {rec.duration:.1f} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    import sys

    from herd_core.cli import CLIError
    from herd_core.mujoco_warnings import route_mujoco_warnings

    route_mujoco_warnings()
    try:
        return run(build_parser().parse_args(argv))
    except (CLIError, ValueError, OSError) as e:  # OSError: a missing --demo, an unwritable --out
        print(f"herd record: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
