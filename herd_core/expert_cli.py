"""The ``herd expert`` subcommand (an entry of :data:`herd_core.cli.COMMANDS`).

    herd expert --task door --demos door-v0_demos.pickle --out runs/door-expert
    herd expert --task door --out runs/door-expert --resume --iters 150   # continue / extend
    herd expert --task ycb:006_mustard_bottle --visual-demo SEQ_DIR --reward sparse \
        --out runs/mustard-expert
    herd eval --task door --robot sawyer --policy runs/door-expert/policy.npz --episodes 100
    herd transfer --task door --robot sawyer --method deps \
        --expert runs/door-expert/policy.npz --out runs/door-deps

Only the standard library is imported at module level: ``herd --help`` stays instant, and
torch / the simulator load when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

HELP = "learn the source-robot (ADROIT) expert from human demonstrations: BC, then DAPG"
# ExpertConfig fields with their own flags; every other field is a generic override
_DEDICATED = ("task", "robot", "demos", "seed", "iters", "workers")
# config.json entries that describe the run but are not ExpertConfig fields
_RECORDED = ("kind", "demos_sha256", "demo_count", "demo_pairs")


def _override_fields() -> list[tuple[str, Any]]:
    from herd_core.expert import ExpertConfig

    return [(f.name, f.default if f.default is not MISSING else None)
            for f in fields(ExpertConfig) if f.name not in _DEDICATED]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from herd_core.cli import bool_argument, int_tuple  # here: herd_core.cli imports this module

    p.add_argument("--task", required=True,
                   help="door | hammer | relocate (with --demos) or ycb:<object> (with "
                   "--visual-demo), e.g. ycb:006_mustard_bottle")
    p.add_argument("--demos", type=Path,
                   help="demonstration pickle (Hand Manipulation Suite format: a list of dicts "
                   "with observations, actions, rewards, init_state_dict); required unless "
                   "--resume")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--robot", help="assembly whose alpha = 0 (the ADROIT hand) is trained on "
                   "(default sawyer; jaco gives the same hand)")
    p.add_argument("--iters", type=int, help="DAPG iterations in total (default 100)")
    p.add_argument("--seed", type=int, help="default 0")
    p.add_argument("--workers", type=int, help="sampler worker processes (default 2; 0: in-process)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="threads of the BC/NPG updates (default 1: results depend on the count)")
    g = p.add_argument_group("config overrides (ExpertConfig fields; defaults: hand_dapg's "
                             "DAPG config with the DAPG paper's lambda0 = 0.1, lambda1 = 0.95)")
    for name, default in _override_fields():
        flag = "--" + name.replace("_", "-")
        if name == "stop_success":
            g.add_argument(flag, type=float, help="end once an evaluation reaches this success "
                           "rate (default: run all iterations)")
        elif isinstance(default, bool):
            g.add_argument(flag, type=bool_argument, metavar="BOOL", help=f"default {default}")
        elif isinstance(default, tuple):
            g.add_argument(flag, type=int_tuple, metavar="N,N",
                           help=f"default {','.join(map(str, default))}")
        elif isinstance(default, (int, float, str)) and not isinstance(default, bool):
            g.add_argument(flag, type=type(default), help=f"default {default}")
        else:
            raise TypeError(f"no CLI type for ExpertConfig.{name}")


def _config(args: argparse.Namespace):
    from herd_core.cli import CLIError
    from herd_core.expert import ExpertConfig
    from herd_core.runs import RunDir

    overrides = {name: getattr(args, name) for name, _ in _override_fields()
                 if getattr(args, name) is not None}
    for name in ("robot", "seed", "iters", "workers"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.demos is not None:
        if not args.demos.is_file():
            raise CLIError(f"demonstration file not found: {args.demos}")
        overrides["demos"] = str(args.demos.resolve())
    if args.resume and (args.out / "config.json").is_file():
        # The run's own settings are the base; flags given now must agree with them
        # (train_expert refuses any change but the runtime fields).
        try:
            saved = RunDir.read_only(args.out).config()
        except (ValueError, OSError) as e:
            raise CLIError(str(e)) from None
        if saved.get("kind") != "herd-expert-v1":
            raise CLIError(f"{args.out} holds a different run (not a herd expert run)")
        if saved.get("task") != args.task:
            raise CLIError(f"{args.out} holds a different run; task: run has "
                           f"{saved.get('task')!r}, asked for {args.task!r}")
        for key in _RECORDED:
            saved.pop(key, None)
        return ExpertConfig.from_json(saved).replace(**overrides)
    if overrides.get("visual_demo"):
        visual = Path(overrides["visual_demo"])
        if not visual.exists():
            raise CLIError(f"visual demonstration not found: {visual}")
        overrides["visual_demo"] = str(visual.resolve())
    elif args.demos is None:
        raise CLIError("--demos PATH (a glove demonstration file) or --visual-demo PATH (a "
                       "DexYCB / DexMV sequence for a ycb:<object> task) is required")
    return ExpertConfig(task=args.task, **overrides)


class _Progress:
    """tqdm bar over the run's steps (BC + DAPG iterations) with success and episodes."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        self.success: float | None = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="it", dynamic_ncols=True, desc="expert")

    def __call__(self, record: dict) -> None:
        if record.get("success_rate") is not None:
            self.success = record["success_rate"]
        if self.bar is None:
            return
        self.bar.n = int(record["step"]) + 1
        succ = "-" if self.success is None else f"{self.success:.2f}"
        batch = record.get("batch_success_rate")
        stage = record.get("curriculum_start")
        self.bar.set_postfix_str(
            f"{record['kind']} eval {succ} batch {'-' if batch is None else f'{batch:.2f}'} "
            f"episodes {record['sim_episodes']}" + (f" start: {stage}" if stage else ""),
            refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    from herd_core.cli import CLIError

    if args.torch_threads < 1:
        raise CLIError("--torch-threads must be at least 1")
    try:
        cfg = _config(args)
    except ValueError as e:    # ExpertConfig validation
        raise CLIError(str(e)) from None
    import torch

    from herd_core.expert import train_expert

    # A process-wide setting, made here at the entry point (library code never touches it).
    torch.set_num_threads(args.torch_threads)
    progress = _Progress(cfg.iters + 1, enabled=not args.no_progress and sys.stderr.isatty())
    try:
        result = train_expert(cfg, args.out, resume=args.resume, progress=progress)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as e:
        raise CLIError(str(e)) from None
    finally:
        progress.close()
    print(json.dumps({"status": result.status, "run": str(result.run_dir),
                      "policy": str(Path(str(result.run_dir)) / "policy.npz"),
                      "bc_success_rate": result.bc_success_rate,
                      "success_rate": result.success_rate, "dapg_iterations": result.train_iters,
                      "sim_episodes": result.sim_episodes, "env_steps": result.env_steps,
                      "wall_time": round(result.wall_time, 1)}))
    return 0


COMMAND = (HELP, add_arguments, run)
