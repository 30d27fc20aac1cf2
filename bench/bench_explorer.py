"""Explorer scene cost: Python time per frame while replaying, and slider → scene update.

Scene: the explorer's full combined scene of ``--task`` × ``--robot`` (table, door, the robot
arm, the ADROIT hand and the gripper), no browser connected, so this is the server-side
Python cost that bounds the frame rate and the slider latency
(shared/reference/viser-and-mujoco.md §1.3). Three layouts draw the same geoms:

* ``explorer``: :class:`app.scene.MujocoScene` as the explorer builds it: batched instances
  per shape, rigid robot meshes merged per body, collision stand-ins left out;
* ``batched``: the same scene without the per-body merge (one batch per mesh asset);
* ``naive``: one ``add_mesh_simple`` node per geom, posed and scaled one by one.

1. *Frame*: a policy (random weights, deterministic) is replayed on F(α) and every env step
   is pushed to the scene; timed is the scene update alone (the env step is reported apart).
2. *Slider*: one α entry dragged through 20 values; timed from the new α to the updated
   scene: ``env.set_alpha`` + the mesh morph + rescaling the nodes (``refresh_shapes``), or
   the per-node equivalent. ``explorer end-to-end`` times the real path of a slider event:
   the GUI callback, the command queue and the apply on the simulation thread.

Layouts alternate within each repetition so that machine noise hits all alike; medians are
printed with ratios. Nothing is asserted.

    python bench/bench_explorer.py [--task door] [--robot sawyer] [--frames 150] [--reps 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import viser

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.morph import MeshMorph, collision_standins, rigid_mesh_geoms  # noqa: E402
from app.scene import MujocoScene, SceneConfig, mat2quat  # noqa: E402

_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)


class NaiveScene:
    """One node per geom (the MjxWebVis pattern), posed and scaled one setter at a time."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, geoms: np.ndarray):
        self.server = server
        self.geoms = geoms
        box_v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                         dtype=np.float32)
        box_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
                         dtype=np.uint32)
        self.handles = []
        self.is_mesh = np.array([model.geom_type[g] == _MESH for g in geoms])
        for g in geoms:
            if model.geom_type[g] == _MESH:
                mid = model.geom_dataid[g]
                v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
                f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
                verts, faces = model.mesh_vert[v0:v0 + nv], model.mesh_face[f0:f0 + nf]
            else:
                verts, faces = box_v, box_f
            self.handles.append(server.scene.add_mesh_simple(f"/naive/geom{g}", verts, faces))

    def update(self, data: mujoco.MjData) -> None:
        pos = data.geom_xpos[self.geoms]
        quat = mat2quat(data.geom_xmat[self.geoms])
        with self.server.atomic():
            for h, p, q in zip(self.handles, pos, quat, strict=True):
                h.position = p
                h.wxyz = q

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData, mesh_scale: np.ndarray) -> None:
        scales = np.where(self.is_mesh[:, None], mesh_scale[self.geoms],
                          model.geom_size[self.geoms])
        pos = data.geom_xpos[self.geoms]
        quat = mat2quat(data.geom_xmat[self.geoms])
        with self.server.atomic():
            for h, s, p, q in zip(self.handles, scales, pos, quat, strict=True):
                h.scale = tuple(float(x) for x in s)
                h.position = p
                h.wxyz = q


def _median_ms(samples: list[float]) -> float:
    return float(np.median(samples) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="door")
    ap.add_argument("--robot", default="sawyer")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()

    import herd_core
    from herd_core.policy import GaussianMLPPolicy

    env = herd_core.make_env(args.task, args.robot, seed=0)
    model, data, space = env.model, env.data, env.space
    policy = GaussianMLPPolicy.random(env.observation_space.shape[0],
                                      env.action_space.shape[0], seed=0)
    morph = MeshMorph(model, space)
    exclude = collision_standins(model)
    rigid = rigid_mesh_geoms(model, space, morph.scaled_geoms)

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    layouts = {
        "explorer": MujocoScene(server, model, SceneConfig(root="/explorer"), exclude=exclude,
                                rigid_meshes=rigid),
        "batched": MujocoScene(server, model, SceneConfig(root="/batched"), exclude=exclude),
    }
    shown = layouts["explorer"].geom_ids
    shown = shown[np.asarray(model.geom_type)[shown] != int(mujoco.mjtGeom.mjGEOM_PLANE)]
    layouts["naive"] = NaiveScene(server, model, shown)
    print(f"{args.task} / {args.robot}: {model.ngeom} geoms, {len(shown)} drawn; handles: "
          f"explorer {len(layouts['explorer'].handles)}, batched "
          f"{len(layouts['batched'].handles)}, naive {len(shown)}")

    # 1. frames while replaying -------------------------------------------------------------
    print("\n1. Python time per frame while replaying (scene update only), median ms")
    print(f"{'α':>5} {'env.step':>9} {'explorer':>9} {'batched':>9} {'naive':>9} "
          f"{'naive/explorer':>15}")
    for a in (0.0, 0.5, 1.0):
        env.set_alpha(np.full(space.dim, a))
        scale = morph.scale(model)
        for name in ("explorer", "batched"):
            layouts[name].refresh_shapes(model, scale)
        obs, _ = env.reset(seed=0)
        frames = []
        step_t = []
        for _ in range(args.frames):  # pre-simulate: every layout gets the same states
            t0 = time.perf_counter()
            obs, *_ = env.step(policy.act(obs))
            step_t.append(time.perf_counter() - t0)
            frames.append((data.geom_xpos.copy(), data.geom_xmat.copy()))
        fake = mujoco.MjData(model)
        times: dict[str, list[float]] = {k: [] for k in layouts}
        for rep in range(args.reps):
            order = list(layouts) if rep % 2 == 0 else list(reversed(layouts))
            for name in order:
                scene = layouts[name]
                for xpos, xmat in frames:
                    fake.geom_xpos[:] = xpos
                    fake.geom_xmat[:] = xmat
                    t0 = time.perf_counter()
                    scene.update(fake)
                    server.flush()
                    times[name].append(time.perf_counter() - t0)
        m = {k: _median_ms(v) for k, v in times.items()}
        print(f"{a:>5.1f} {_median_ms(step_t):>9.3f} {m['explorer']:>9.3f} {m['batched']:>9.3f} "
              f"{m['naive']:>9.3f} {m['naive'] / m['explorer']:>15.1f}")

    # 2. slider -> scene ----------------------------------------------------------------------
    print("\n2. slider change -> scene updated (set_alpha + morph + rescale), median ms")
    env.set_alpha(np.full(space.dim, 0.3))
    env.reset(seed=0)
    i = space.names.index("ff_shape")
    drag = np.concatenate([np.linspace(0.3, 0.9, 10), np.linspace(0.9, 0.3, 10)])
    times = {k: [] for k in layouts}
    alpha = env.alpha
    for rep in range(args.reps):
        order = list(layouts) if rep % 2 == 0 else list(reversed(layouts))
        for name in order:
            scene = layouts[name]
            for v in drag:
                alpha[i] = v
                t0 = time.perf_counter()
                env.set_alpha(alpha)
                scale = morph.scale(model)
                if isinstance(scene, NaiveScene):
                    scene.refresh(model, data, scale)
                else:
                    scene.update(data)
                    scene.refresh_shapes(model, scale)
                server.flush()
                times[name].append(time.perf_counter() - t0)
    m = {k: _median_ms(v) for k, v in times.items()}
    t0 = time.perf_counter()
    env.set_alpha(alpha)
    set_alpha_ms = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    morph.scale(model)
    morph_ms = (time.perf_counter() - t0) * 1e3
    print(f"explorer {m['explorer']:.2f}   batched {m['batched']:.2f}   naive {m['naive']:.2f}   "
          f"naive/explorer {m['naive'] / m['explorer']:.1f}x   (of which set_alpha "
          f"{set_alpha_ms:.2f}, mesh morph {morph_ms:.2f})")
    server.stop()

    # The real path: GUI callback -> queue -> simulation thread applies (replay running).
    from app.explorer import Explorer, ExplorerConfig

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    ex = Explorer(server, ExplorerConfig(sampler_workers=0), owns_server=True).start()
    try:
        ex.call(lambda: ex.replay.set_policy(policy, "random policy"))
        slider = ex.sliders["ff_shape"]
        lat = []
        for rep in range(args.reps):
            for v in drag:
                t0 = time.perf_counter()
                slider.value = float(np.round(v + 1e-3 * rep, 4))
                ex.settle()
                lat.append(time.perf_counter() - t0)
        print(f"explorer end-to-end (slider event -> scene updated, replay running): "
              f"median {_median_ms(lat):.2f} ms, p90 {np.percentile(lat, 90) * 1e3:.2f} ms")
    finally:
        ex.stop()


if __name__ == "__main__":
    main()
