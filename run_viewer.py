"""Open the herd evolution explorer: ``python run_viewer.py [--task door --robot sawyer]``.

With no arguments: the door scene with the ADROIT → Sawyer evolution at α = 0, no download,
no policy; the URL is printed (default http://127.0.0.1:8080). ``--policy FILE`` replays a
herd .npz checkpoint or a DAPG pickle, ``--run DIR`` opens a transfer run folder, ``--xml
PATH`` shows any MJCF file in the plain viewer instead. ``main(argv)`` is
:func:`app.cli.view_main` (``herd view``).

:func:`load_source` is the plain viewer's model choice, kept for scripts that use it:

1. ``--xml PATH``: any MJCF file, stepped passively (``mj_step`` with zero controls).
2. ``herd_core.make_env(task, robot)``: the herd environment, stepped with zero actions.
3. If herd_core has no ``make_env``: gymnasium-robotics' own ADROIT scene, passive.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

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
    """The explorer's flags (``--task --robot --host --port --policy --xml`` and more)."""
    from app.cli import build_view_parser

    return build_view_parser("run_viewer.py")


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
    zero = np.zeros(env.action_space.shape or (0,), dtype=env.action_space.dtype)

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
    from app.cli import view_main

    return view_main(argv, prog="run_viewer.py")


if __name__ == "__main__":
    raise SystemExit(main())
