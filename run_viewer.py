"""Open a herd scene in the browser: ``python run_viewer.py --task door --robot sawyer``.

Model source, in order:

1. ``--xml PATH``: any MJCF file, stepped passively (``mj_step`` with zero controls).
2. ``herd_core.make_env(task, robot)``: the herd environment, stepped with zero actions
   through ``env.step`` (resetting when an episode ends).
3. If herd_core has no ``make_env`` yet: gymnasium-robotics' own ADROIT scene for the
   task, stepped passively. The line printed at start says which one is shown.

``main(argv)`` is importable so that ``herd view`` can reuse it.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from app.viewer import serve

TASKS = ("door", "hammer", "relocate")
ROBOTS = ("sawyer", "jaco")


@dataclass
class Source:
    """What the viewer shows and how it advances."""

    model: mujoco.MjModel
    data: mujoco.MjData
    label: str
    step_fn: Callable[[mujoco.MjModel, mujoco.MjData], Any] | None = None
    reset_fn: Callable[[mujoco.MjModel, mujoco.MjData], Any] | None = None
    close: Callable[[], None] = field(default=lambda: None)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="run_viewer.py", description="Open a herd scene in the browser viewer.")
    p.add_argument("--task", choices=TASKS, default="door")
    p.add_argument("--robot", choices=ROBOTS, default="sawyer")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (0.0.0.0 exposes the viewer to the network)")
    p.add_argument("--port", type=int, default=8080, help="0 lets the OS choose")
    p.add_argument("--policy", type=Path, default=None,
                   help="policy file to replay (stored; replay comes with the explorer)")
    p.add_argument("--xml", type=Path, default=None, help="view this MJCF file instead")
    return p


def _passive(model: mujoco.MjModel, label: str) -> Source:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # step_fn None: the viewer's default is mj_step, with ctrl left at zero.
    return Source(model, data, label)


def load_source(args: argparse.Namespace) -> Source:
    """Pick the model to show from parsed arguments (see the module docstring)."""
    if args.xml is not None:
        model = mujoco.MjModel.from_xml_path(str(args.xml))
        return _passive(model, f"MJCF file {args.xml} (passive stepping)")

    try:
        from herd_core import make_env  # type: ignore[attr-defined]
    except (ImportError, AttributeError) as e:
        from herd_core.assets import adroit_asset_dir

        xml = adroit_asset_dir() / f"adroit_{args.task}.xml"
        model = mujoco.MjModel.from_xml_path(str(xml))
        return _passive(model, f"gymnasium-robotics ADROIT {args.task} scene {xml.name} "
                               f"(passive stepping; --robot {args.robot} needs "
                               f"herd_core.make_env, not available: {e})")

    env = make_env(args.task, args.robot)
    env.reset(seed=0)
    unwrapped = env.unwrapped
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)

    def step(model: mujoco.MjModel, data: mujoco.MjData) -> None:
        _, _, terminated, truncated, _ = env.step(zero)
        if terminated or truncated:
            env.reset()

    def reset(model: mujoco.MjModel, data: mujoco.MjData) -> None:
        env.reset()

    return Source(unwrapped.model, unwrapped.data,
                  f"herd env {args.task} with robot {args.robot} (zero actions)",
                  step_fn=step, reset_fn=reset, close=env.close)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.policy is not None:
        print(f"policy {args.policy}: replay comes with the explorer")
    source = load_source(args)
    print(f"showing: {source.label}")
    viewer = serve(source.model, source.data, host=args.host, port=args.port,
                   step_fn=source.step_fn, reset_fn=source.reset_fn)
    try:
        viewer.wait()  # until Ctrl+C
    finally:
        viewer.stop()
        source.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
