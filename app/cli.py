"""Command lines of the explorer: ``view`` (``herd view``, ``run_viewer.py``) and ``record``.

The lead's ``herd_core.cli`` may expose them as subcommands without importing viser at
start-up: ``from app.cli import view_main, record_main`` inside the handler.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from herd_core.cli import non_negative_int

TASKS = ("door", "hammer", "relocate")
ROBOTS = ("sawyer", "jaco")


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a TCP port (0 to 65535; 0 lets the "
                                         "OS choose)")
    return port


def build_view_parser(prog: str = "herd view") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description="Open the herd evolution explorer in the browser (defaults: "
                               "the door task, the ADROIT → Sawyer evolution at α = 0).")
    p.add_argument("--task", choices=TASKS, default="door")
    p.add_argument("--robot", choices=ROBOTS, default="sawyer")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (0.0.0.0 exposes the explorer to the network)")
    p.add_argument("--port", type=_port, default=8080, help="0 lets the OS choose")
    p.add_argument("--policy", type=Path, default=None,
                   help="policy to replay: a herd .npz checkpoint or a DAPG .pickle")
    p.add_argument("--run", type=Path, default=None, help="transfer run folder to inspect")
    p.add_argument("--xml", type=Path, default=None,
                   help="view this MJCF file instead (plain viewer, passive stepping)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=non_negative_int, default=1,
                   help="rollout processes for the Jacobian and training (0: in-process)")
    return p


def view_main(argv: Sequence[str] | None = None, *, prog: str = "herd view") -> int:
    parser = build_view_parser(prog)
    args = parser.parse_args(argv)
    for flag in ("policy", "run", "xml"):
        path = getattr(args, flag)
        if path is not None and not path.exists():
            parser.error(f"--{flag} {path}: no such file or folder")
    from herd_core.mujoco_warnings import route_mujoco_warnings

    route_mujoco_warnings()
    if args.xml is not None:
        import mujoco

        from app.viewer import serve

        try:
            model = mujoco.MjModel.from_xml_path(str(args.xml))
        except ValueError as e:  # MuJoCo's parse and compile errors
            parser.error(f"--xml {args.xml}: {e}")
        viewer = serve(model, mujoco.MjData(model), host=args.host, port=args.port)
        viewer.wait()
        return 0

    from app.explorer import ExplorerConfig, serve_explorer

    try:
        explorer = serve_explorer(ExplorerConfig(task=args.task, robot=args.robot,
                                                 policy=args.policy, run=args.run,
                                                 seed=args.seed, sampler_workers=args.workers),
                                  host=args.host, port=args.port, strict=True)
    except ValueError as e:  # a --policy or --run that cannot be opened on this robot
        parser.error(str(e))
    explorer.wait()  # until Ctrl+C
    return 0


def record_main(argv: Sequence[str] | None = None) -> int:
    from app.record import main

    return main(argv)
