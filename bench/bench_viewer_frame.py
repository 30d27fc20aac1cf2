"""Python time per frame of ``MujocoScene.update`` vs a naive one-node-per-geom layout.

Scene: gymnasium-robotics' ADROIT door (or --task), no browser connected, so this is the
server-side Python cost that bounds the frame rate (shared/reference/viser-and-mujoco.md
§1.3). Both layouts draw the same geoms and get the same quaternions (vectorised
``mat2quat``), so the difference is the handle layout only. Frames are pre-simulated with
random controls; the two layouts are timed in interleaved repetitions (order alternating)
so that machine noise hits both alike. Prints medians and the ratio; asserts nothing.

    python bench/bench_viewer_frame.py [--task door] [--frames 120] [--reps 5]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import viser

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.scene import MujocoScene, mat2quat  # noqa: E402
from herd_core.assets import adroit_asset_dir  # noqa: E402


class NaiveScene:
    """One ``add_mesh_simple`` node per geom, posed one by one (the MjxWebVis pattern)."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, geoms: np.ndarray):
        self.server = server
        self.geoms = geoms
        box = (np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                         [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float32),
               np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                         [2, 3, 7], [2, 7, 6], [0, 4, 7], [0, 7, 3], [1, 2, 6], [1, 6, 5]],
                        dtype=np.uint32))
        self.handles = []
        for g in geoms:
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                mid = model.geom_dataid[g]
                v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
                f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
                verts, faces = model.mesh_vert[v0:v0 + nv], model.mesh_face[f0:f0 + nf]
            else:
                verts, faces = box[0] * model.geom_size[g], box[1]
            self.handles.append(server.scene.add_mesh_simple(f"/naive/geom{g}", verts, faces))

    def update(self, data: mujoco.MjData) -> None:
        pos = data.geom_xpos[self.geoms]
        quat = mat2quat(data.geom_xmat[self.geoms])
        with self.server.atomic():
            for h, p, q in zip(self.handles, pos, quat, strict=True):
                h.position = p
                h.wxyz = q


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="door", choices=("door", "hammer", "relocate"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()

    xml = adroit_asset_dir() / f"adroit_{args.task}.xml"
    model = mujoco.MjModel.from_xml_path(str(xml))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    frames = []
    for _ in range(args.frames):
        data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data, 5)  # 0.01 s of sim per frame
        frames.append(copy.copy(data))

    server_b = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server_n = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        batched = MujocoScene(server_b, model)
        shown = np.array([g for g in batched.geom_ids
                          if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE])
        naive = NaiveScene(server_n, model, shown)
        layouts = {"batched": batched.update, "naive": naive.update}
        per_frame: dict[str, list[float]] = {k: [] for k in layouts}
        for rep in range(args.reps):
            order = list(layouts) if rep % 2 == 0 else list(layouts)[::-1]
            for name in order:
                fn = layouts[name]
                t0 = time.perf_counter()
                for f in frames:
                    fn(f)
                per_frame[name].append((time.perf_counter() - t0) / len(frames))
    finally:
        server_b.stop()
        server_n.stop()

    n_handles = len(batched.handles)
    print(f"\nADROIT {args.task}: {len(shown)} drawn geoms (+ planes), {args.frames} frames "
          f"x {args.reps} interleaved reps")
    med = {k: float(np.median(v)) * 1e3 for k, v in per_frame.items()}
    print(f"  batched ({n_handles} handles):  {med['batched']:.3f} ms/frame  "
          f"(reps: {', '.join(f'{x * 1e3:.3f}' for x in per_frame['batched'])})")
    print(f"  naive   ({len(shown)} handles):  {med['naive']:.3f} ms/frame  "
          f"(reps: {', '.join(f'{x * 1e3:.3f}' for x in per_frame['naive'])})")
    print(f"  naive / batched = {med['naive'] / med['batched']:.1f}x")


if __name__ == "__main__":
    main()
