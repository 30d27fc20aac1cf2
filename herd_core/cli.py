"""The ``herd`` command line: thin wrappers over :mod:`herd_core.transfer` and evaluation.

Subcommands live in :data:`COMMANDS` (name → help, add_arguments, run); adding one (``export``,
``view``) means adding an entry. Heavy modules (torch, the simulator) are imported inside the
``run`` functions, so ``herd --help`` is instant and spawned sampler workers, which re-import
the main module, do not pull torch in.

    herd transfer --task door --robot sawyer --method deps --expert door-v0.pickle --out runs/d0
    herd transfer --out runs/d0 --resume              # continue a killed or budget-limited run
    herd status runs/d0                               # where it stands (running, phase, α, ...)
    herd fork runs/d0 --out runs/d0s --eval-deterministic false   # branch it, other protocol
    herd eval --task door --robot sawyer --policy runs/d0/policy.npz --alpha 1 --episodes 100
    herd sweep --task door --robot sawyer --policy door-v0.pickle --base 0 --value 0.3
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import MISSING, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from herd_core.runs import RunDir

# TransferConfig fields with their own flags (the rest become generic overrides)
_DEDICATED = ("task", "robot", "method", "expert", "seed", "workers", "max_iters")


class CLIError(Exception):
    """A user error: printed as ``herd: error: ...`` with exit code 2, no traceback."""


def bool_argument(text: str) -> bool:
    """argparse type: true/false, yes/no, on/off, 1/0 (also ``herd expert``'s)."""
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def int_tuple(text: str) -> tuple[int, ...]:
    """argparse type: comma-separated integers (also ``herd expert``'s)."""
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def non_negative_int(text: str) -> int:
    """argparse type: a whole number >= 0 (also the explorer's ``--workers``)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected 0 or more, got {n}")
    return n


def _override_fields() -> list[tuple[str, Any]]:
    from herd_core.transfer import TransferConfig

    out = []
    for f in fields(TransferConfig):
        if f.name in _DEDICATED:
            continue
        default = f.default if f.default is not MISSING else None
        out.append((f.name, default))
    return out


# -- transfer -----------------------------------------------------------------------------------
def _transfer_arguments(p: argparse.ArgumentParser) -> None:
    from herd_core.transfer import METHODS

    # task, robot and method are required for a new run; --resume reads them from the run
    p.add_argument("--task", help="door | hammer | relocate")
    p.add_argument("--robot", help="sawyer | jaco")
    p.add_argument("--method", choices=METHODS)
    p.add_argument("--expert", type=Path, help="source policy (DAPG pickle or herd .npz); "
                   "required for deps and revolver")
    p.add_argument("--seed", type=int, help="default 0")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint")
    p.add_argument("--workers", type=int, help="sampler worker processes (default 2; 0: in-process)")
    p.add_argument("--max-iters", type=int, help="stop after this many NPG iterations in total")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="threads of the NPG update (default 1: results depend on the thread "
                   "count, and one thread degrades least on a busy machine)")
    _override_arguments(p.add_argument_group(
        "config overrides (TransferConfig fields; defaults: paper table 5)"))


def _override_arguments(g) -> None:
    for name, default in _override_fields():
        flag = "--" + name.replace("_", "-")
        if isinstance(default, bool):
            g.add_argument(flag, type=bool_argument, metavar="BOOL", help=f"default {default}")
        elif isinstance(default, tuple):
            g.add_argument(flag, type=int_tuple, metavar="N,N",
                           help=f"default {','.join(map(str, default))}")
        elif isinstance(default, (int, float, str)):
            g.add_argument(flag, type=type(default), help=f"default {default}")
        else:
            raise TypeError(f"no CLI type for TransferConfig.{name}")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {name: getattr(args, name) for name, _ in _override_fields()
            if getattr(args, name) is not None}


def _transfer_config(args: argparse.Namespace):
    from herd_core.runs import RunDir
    from herd_core.transfer import TransferConfig

    overrides = _overrides(args)
    for name in ("seed", "workers", "max_iters"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.expert is not None:
        overrides["expert"] = str(args.expert)
    if args.resume and (args.out / "config.json").is_file():
        # The run's own settings are the base; flags given now must agree with them
        # (transfer.run refuses any change other than the runtime fields).
        saved = RunDir.read_only(args.out).config()
        saved.pop("alpha_dim", None)
        asked = {"task": args.task, "robot": args.robot, "method": args.method}
        wrong = [f"{k}: run has {saved.get(k)!r}, asked for {v!r}" for k, v in asked.items()
                 if v is not None and saved.get(k) != v]
        if wrong:
            raise CLIError(f"{args.out} holds a different run; " + "; ".join(wrong))
        base = TransferConfig.from_json(saved)
        return base.replace(**overrides)
    missing = [f"--{k}" for k in ("task", "robot", "method") if getattr(args, k) is None]
    if missing:
        raise CLIError(f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} required"
                       + (f" ({args.out} holds no run to resume)" if args.resume else ""))
    if args.method != "scratch":
        if args.expert is None:
            raise CLIError(f"--method {args.method} needs --expert PATH")
        if not args.expert.is_file():
            raise CLIError(f"expert policy not found: {args.expert}")
    return TransferConfig(task=args.task, robot=args.robot, method=args.method, **overrides)


class _Progress:
    """tqdm bar over ‖α‖/‖1‖ with success rate, episodes and iterations as postfix."""

    def __init__(self, enabled: bool) -> None:
        self.bar = None
        self.last_success: float | None = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=1.0, unit="α", dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n:.3f}/1 [{elapsed}] {postfix}")

    def __call__(self, record: dict) -> None:
        if record.get("success_rate") is not None:
            self.last_success = record["success_rate"]
        if self.bar is None:
            return
        self.bar.n = min(1.0, float(record["alpha_progress"]))
        succ = "-" if self.last_success is None else f"{self.last_success:.2f}"
        self.bar.set_postfix_str(f"phase {record['phase']} {record['kind']} success {succ} "
                                 f"episodes {record['sim_episodes']} iters {record['train_iters']}",
                                 refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _transfer_run(args: argparse.Namespace) -> int:
    from herd_core.evolution import alpha_progress
    from herd_core.transfer import run

    try:
        cfg = _transfer_config(args)
    except ValueError as e:   # TransferConfig validation
        raise CLIError(str(e)) from None
    if args.torch_threads < 1:
        raise CLIError("--torch-threads must be at least 1")
    import torch

    # A process-wide setting, made here at the entry point (library code never touches it).
    torch.set_num_threads(args.torch_threads)
    progress = _Progress(enabled=not args.no_progress and sys.stderr.isatty())
    try:
        result = run(cfg, args.out, resume=args.resume, progress=progress)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise CLIError(str(e)) from None
    except KeyboardInterrupt:
        # Every complete iteration is already on disk (atomic writes), so Ctrl-C is a pause.
        progress.close()
        print(f"\ninterrupted; {args.out} keeps every complete iteration. Resume with: "
              f"herd transfer --out {args.out} --resume", file=sys.stderr)
        return 130
    finally:
        progress.close()
    print(json.dumps({"status": result.status, "run": str(result.run_dir),
                      "alpha_progress": alpha_progress(result.alpha),
                      "success_rate": result.success_rate, "sim_episodes": result.sim_episodes,
                      "env_steps": result.env_steps, "train_iters": result.train_iters,
                      "phases": result.phases, "wall_time": round(result.wall_time, 1)}))
    return 0


# -- fork ---------------------------------------------------------------------------------------
def _fork_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, metavar="RUN", help="a stopped or finished transfer run folder")
    p.add_argument("--out", type=Path, required=True, help="the new run folder")
    p.add_argument("--log-std-shift", type=float, default=0.0, metavar="X",
                   help="move every action's log_std by X <= 0 in the policy the fork starts "
                   "from (down to min_log_std): less exploration noise, once")
    _override_arguments(p.add_argument_group(
        "settings to change from the fork's first step on (TransferConfig fields)"))


def _fork_run(args: argparse.Namespace) -> int:
    from herd_core.transfer import fork

    try:
        new = fork(args.run, args.out, log_std_shift=args.log_std_shift, **_overrides(args))
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise CLIError(str(e)) from None
    from herd_core.runs import fork_changes_text

    info = new.fork_info() or {}
    print(f"{new.path}: fork of {info['parent']} at step {info['step']:,} (phase "
          f"{info['phase']}); {fork_changes_text(info)}. Go on with: herd transfer "
          f"--out {new.path} --resume")
    return 0


# -- eval ---------------------------------------------------------------------------------------
def _eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", help="door | hammer | relocate | ycb:<object>@<retarget.npz> "
                   "(required unless --run)")
    p.add_argument("--robot", help="sawyer | jaco (an assembly at --alpha) | adroit (the hand "
                   "alone) (required unless --run)")
    p.add_argument("--policy", type=Path,
                   help="DAPG pickle or herd .npz (required unless --run)")
    p.add_argument("--alpha",
                   help="0 (source), 1 (target), a number a (α = a·1), or a .json/.npy file; "
                   "a run's phases/NNNN.json is that phase's robot, so --run R --phase A --alpha "
                   "R/phases/B.json plays phase A's policy on phase B's robot (default 0, or "
                   "with --run the run's robot)")
    p.add_argument("--run", type=Path,
                   help="a transfer run folder (may be running): its task and robot, its newest "
                   "policy (the last checkpoint, or policy.npz once finished) on the robot it "
                   "is at (the phase's target while it trains, F(1) once finished)")
    p.add_argument("--phase", type=int,
                   help="with --run: the policy that finished this phase, on that phase's robot")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stochastic", action="store_true", help="sample actions (default: mean)")
    _ik_max_step_argument(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _ik_max_step_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ik-max-step", type=float,
                   help="the robot arm controller's step limit, rad per env step (default: the "
                   "run's with --run, else 0.25)")


def ik_max_step_setting(value: float | None, run: RunDir | None = None) -> float:
    """An --ik-max-step value, checked; without one, ``run``'s own setting (runs from before it
    have the default), else the default. A bad value is a :class:`CLIError`."""
    from herd_core.control import DEFAULT_IK_MAX_STEP, check_ik_max_step

    try:
        if value is None:
            return DEFAULT_IK_MAX_STEP if run is None else run.ik_max_step()
        return check_ik_max_step(value)
    except ValueError as e:
        raise CLIError(str(e)) from None


def _ik_max_step(args: argparse.Namespace) -> float:
    """--ik-max-step, else the --run folder's own setting (read only when needed)."""
    from herd_core.runs import RunDir

    try:
        run = (RunDir.read_only(args.run)
               if args.ik_max_step is None and args.run is not None else None)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return ik_max_step_setting(args.ik_max_step, run)


def parse_alpha(text: str, dim: int):
    """α from the command line: a number a in [0, 1] (α = a·1) or a .json / .npy file."""
    import numpy as np

    path = Path(text)
    if path.suffix in (".json", ".npy"):
        if not path.is_file():
            raise CLIError(f"alpha file not found: {path}")
        try:
            data = (np.load(path, allow_pickle=False) if path.suffix == ".npy"
                    else json.loads(path.read_text()))
        except (ValueError, OSError) as e:   # json.JSONDecodeError is a ValueError
            raise CLIError(f"{path}: not a readable alpha file ({e})") from None
        # an array, a bare list, or a record holding one: a metrics line's "alpha", or a
        # phases/NNNN.json's robot (where it ended, or its target while it trains)
        if isinstance(data, dict):
            from herd_core.runs import phase_robot

            keys = ("alpha", "alpha_end", "target", "alpha_start")
            if not any(data.get(k) is not None for k in keys):
                raise CLIError(f"{path} holds none of {', '.join(keys)}")
            data = data["alpha"] if data.get("alpha") is not None else phase_robot(data)
        try:
            alpha = np.asarray(data, dtype=np.float64)
        except (TypeError, ValueError):
            raise CLIError(f"{path}: alpha must be a list of numbers") from None
    else:
        try:
            a = float(text)
        except ValueError:
            raise CLIError(f"--alpha must be a number in [0, 1] or a .json/.npy file, "
                           f"got {text!r}") from None
        alpha = np.full(dim, a)
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1)
    if alpha.shape != (dim,):
        raise CLIError(f"alpha must be {dim} numbers in [0, 1], got shape {alpha.shape}")
    if not np.isfinite(alpha).all() or (alpha < 0).any() or (alpha > 1).any():
        bad = int(np.flatnonzero(~(np.isfinite(alpha) & (alpha >= 0) & (alpha <= 1)))[0])
        raise CLIError(f"alpha must be {dim} numbers in [0, 1]; entry {bad} is {alpha[bad]}")
    return alpha


def _eval_run(args: argparse.Namespace) -> int:
    from herd_core.evaluation import evaluate

    if args.episodes < 1:
        raise CLIError("--episodes must be at least 1")
    try:
        task, robot, policy, alpha, what = _subject(args, args.alpha)
        result = evaluate(policy, task, robot, alpha, episodes=args.episodes,
                          seed=args.seed, deterministic=not args.stochastic,
                          ik_max_step=_ik_max_step(args))
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(str(e)) from None
    if what and not args.json:
        print(what)
    if args.json:
        print(json.dumps({"success_rate": result.success_rate,
                          "interval_95": list(result.interval),
                          "successes": result.successes.tolist(),
                          "success_steps": result.success_steps.tolist(),
                          "returns": result.returns.tolist(), "seeds": result.seeds.tolist()}))
    else:
        print(result)
    return 0


def _subject(args: argparse.Namespace, alpha_text: str | None
             ) -> tuple[str, str, Any, Any, str]:
    """(task, robot, policy, α, what) that ``herd eval`` and ``herd sweep`` work on: a run's
    (``--run``), or the one ``--task/--robot/--policy`` and ``alpha_text`` (eval's --alpha,
    sweep's --base; default 0) name; ``what`` says which, "" for the latter."""
    from herd_core.transfer import alpha_dim, load_policy

    if args.run is not None:
        return _run_subject(args, alpha_text)
    missing = [f"--{k}" for k in ("task", "robot", "policy") if getattr(args, k) is None]
    if missing:
        raise CLIError(f"{', '.join(missing)} required (or --run DIR)")
    if args.phase is not None:
        raise CLIError("--phase needs --run")
    policy = load_policy(args.policy)
    alpha = parse_alpha(alpha_text or "0", alpha_dim(args.task, args.robot))
    return args.task, args.robot, policy, alpha, ""


def _run_subject(args: argparse.Namespace, alpha_text: str | None
                 ) -> tuple[str, str, Any, Any, str]:
    """:func:`_subject` of a run: --task/--robot must agree with the run, --policy and
    ``alpha_text`` replace the run's own."""
    import numpy as np

    from herd_core.runs import RunDir, phase_robot, read_json
    from herd_core.transfer import load_policy

    run = RunDir.read_only(args.run)
    cfg = run.config()
    if "alpha_dim" not in cfg:
        raise CLIError(f"{run.path} is not a transfer run (no evolution α)")
    moved = run.placement_change()
    if moved:
        print(f"warning: {moved}; this evaluates its policy on this herd's robots", file=sys.stderr)
    task, robot = str(cfg.get("task")), str(cfg.get("robot"))
    for key, value in (("task", task), ("robot", robot)):
        if getattr(args, key) not in (None, value):
            raise CLIError(f"--{key} {getattr(args, key)}: the run is {task} on {robot}")
    dim = int(cfg["alpha_dim"])
    if args.phase is not None:
        file = run.phase_file(args.phase)
        if not file.is_file():
            count = len(run.phase_files())
            raise CLIError(f"{run.path} has no phase {args.phase} (phases 0 to {count - 1})")
        robot_alpha, where = phase_robot(read_json(file)), f"phase {args.phase}'s robot"
        policy_file = run.phase_file(args.phase, ".npz")
        if args.policy is None and not policy_file.is_file():
            raise CLIError(f"phase {args.phase} saved no policy (it trained nothing); give "
                           "--policy")
        policy = load_policy(args.policy or policy_file)
        source = str(args.policy or f"the policy that finished phase {args.phase}")
    else:
        finished = (run.path / "result.json").is_file()
        files = run.phase_files()
        if finished or cfg.get("method") == "scratch":
            robot_alpha, where = np.ones(dim), "the target F(1)"
        elif files:
            robot_alpha = phase_robot(read_json(files[-1]))
            where = f"phase {int(files[-1].stem)}'s robot"
        else:
            robot_alpha, where = np.zeros(dim), "the source F(0)"
        if args.policy is not None:
            policy, source = load_policy(args.policy), str(args.policy)
        else:
            policy, source = run.latest_policy()
    if alpha_text is not None:
        robot_alpha, where = parse_alpha(alpha_text, dim), f"α = {alpha_text}"
    progress = float(np.linalg.norm(robot_alpha) / np.sqrt(dim))
    what = f"{run.path}: {source} on {where} (‖α‖/‖1‖ {progress:.3f})"
    return task, robot, policy, robot_alpha, what


# -- sweep --------------------------------------------------------------------------------------
def _sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", help="door | hammer | relocate | ycb:<object>... (required unless "
                   "--run)")
    p.add_argument("--robot", help="sawyer | jaco (required unless --run)")
    p.add_argument("--policy", type=Path, help="DAPG pickle or herd .npz (required unless --run)")
    p.add_argument("--base",
                   help="the base robot: a number a (α = a·1) or a .json/.npy file (default 0, "
                   "or with --run the run's robot)")
    p.add_argument("--value", type=float,
                   help="what each moved component is set to (default 0.3; with --run 1: which "
                   "parameters, taken alone to the target, the run's policy cannot yet carry)")
    p.add_argument("--run", type=Path,
                   help="a transfer run folder (may be running): its task, robot, newest policy "
                   "and robot, as for herd eval --run")
    p.add_argument("--phase", type=int,
                   help="with --run: the policy that finished this phase, on that phase's robot")
    p.add_argument("--parameters", default="",
                   help="comma-separated parameter names (default: all of the robot's)")
    p.add_argument("--episodes", type=int, default=10, help="per robot (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--stochastic", action="store_true",
                   help="sample actions, each scene with the same noise draws on every robot "
                   "(default: mean)")
    _ik_max_step_argument(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _sweep_run(args: argparse.Namespace) -> int:
    from herd_core.evaluation import sweep_parameters

    names = [n.strip() for n in args.parameters.split(",") if n.strip()] or None
    try:
        task, robot, policy, base, what = _subject(args, args.base)
        value = args.value if args.value is not None else 1.0 if args.run is not None else 0.3
        result = sweep_parameters(policy, task, robot, base, value,
                                  parameters=names, episodes=args.episodes, seed=args.seed,
                                  workers=args.workers, ik_max_step=_ik_max_step(args),
                                  deterministic=not args.stochastic)
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(str(e)) from None
    if args.json:
        print(json.dumps({"base_alpha": result.base_alpha.tolist(), "value": result.value,
                          "stochastic": not result.deterministic,
                          "episodes": result.episodes, "base_success": result.base_success,
                          "success": dict(zip(result.names, result.success.tolist(),
                                              strict=True))}))
    else:
        if what:
            print(what)
        print(result.table())
    return 0


def _export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, help="door, hammer or relocate")
    p.add_argument("--robot", required=True, help="sawyer or jaco")
    p.add_argument("--alpha", default="0",
                   help="0 (source), 1 (target), a number a (α = a·1), or a .json/.npy file")
    p.add_argument("--out", type=Path, required=True, help="MJCF file to write")
    p.add_argument("--table", action="store_true", help="also print the evolution table")


def _export_run(args: argparse.Namespace) -> int:
    from herd_core.assembly.model import evolution_space, export_mjcf

    try:
        space = evolution_space(args.robot, args.task)
        alpha = parse_alpha(args.alpha, space.dim)
        path = export_mjcf(args.task, args.robot, alpha, args.out)
    except (ValueError, OSError) as e:
        raise CLIError(str(e)) from None
    if args.table:
        print(space.format_table())
    print(f"wrote {path} ({args.task}/{args.robot}, |1 - alpha| = {float(((1 - alpha) ** 2).sum() ** 0.5):.3f})")
    return 0


# -- status -------------------------------------------------------------------------------------
def _status_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="transfer run folder(s)")
    p.add_argument("--json", action="store_true", help="one JSON object per run, one per line")
    p.add_argument("--phases", type=non_negative_int, default=0, metavar="N",
                   help="also list the last N phases (cost, check, step and Jacobian cosines)")


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def _cell(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_phase_rows(rows: list[dict]) -> list[str]:
    """The phase table of ``herd status --phases``."""
    out = [f"  {'phase':>5}  {'‖α‖/‖1‖ from → to':<17}  {'iters':>6}  {'episodes':>8}  "
           f"{'check':>5}  {'success':>7}  {'cos(l,1−α)':>10}  {'cos(J,J₋₁)':>10}"]
    for r in rows:
        iters = "skip" if r["skipped"] else _cell(r["train_iters"], ",")
        span = f"{_cell(r['progress_start'], '.3f')} → {_cell(r['progress_end'], '.3f')}"
        out.append(f"  {r['phase']:>5}  {span:<17}  {iters:>6}  {_cell(r['sim_episodes'], ','):>8}"
                   f"  {_cell(r['check_success_rate'], '.2f'):>5}"
                   f"  {_cell(r['success_rate'], '.2f'):>7}  {_cell(r['step_cos'], '+.2f'):>10}"
                   f"  {'J = 0' if r.get('jacobian_zero') else _cell(r['jacobian_cos'], '+.2f'):>10}")
    return out


def format_status(st, phases: int = 0) -> str:
    """The text ``herd status`` prints for one :class:`herd_core.runs.RunStatus`."""


    c, last = st.config, st.last
    transfer = last is None or "alpha" in last   # herd expert runs share the folder format
    method = c.get("method") or ("expert" if str(c.get("kind", "")).startswith("herd-expert")
                                 else "?")
    head = (f"{st.path}: {method} on {c.get('task')} / {c.get('robot')}, seed "
            f"{c.get('seed')}: {st.state}")
    if st.state == "running":
        head += f" (pid {st.pid})"
    if st.result is not None and isinstance(st.result.get("success_rate"), int | float):
        head += (f" ({'α = 1, ' if transfer else ''}success {st.result['success_rate']:.3f}"
                 f" after {st.result.get('sim_episodes', 0):,} episodes)")
    if st.idle_s is not None:
        head += f", last record {_duration(st.idle_s)} ago"
    if last is None:
        return head + "\n  no step recorded yet"
    lines = [head]
    if st.fork is not None:
        from herd_core.runs import fork_changes_text

        f = st.fork
        lines.append(f"  forked from {f.get('parent')} at step {f.get('step'):,} (phase "
                     f"{f.get('phase')}, {f.get('train_iters') or 0:,} iterations): "
                     f"{fork_changes_text(f)}")
    if st.placement_moved:
        from herd_core.runs import placement_text

        was, now = st.placement_moved
        lines.append(f"  robots: made with the base at {placement_text(was)}; this herd stands it "
                     f"at {placement_text(now)}, so herd eval and the explorer show the run on "
                     "robots it did not train on")
    if transfer and c.get("bootstrap_time_limit", True):   # absent: a run from before it
        lines.append("  value targets bootstrapped at the time limit, which let late "
                     "baselines run away (check: reference_runs/value_baseline.py RUN; a "
                     "fork with --bootstrap-time-limit false ends them there)")
    if transfer:
        lines += _transfer_lines(st)
    elif last.get("curriculum_stage") is not None:
        lines.append(f"  curriculum stage {last['curriculum_stage']} (episodes start at "
                     f"{last.get('curriculum_start')}), its success "
                     f"{_cell(last.get('stage_success_rate'), '.2f')}")
    _count_lines(st, lines, transfer)
    if phases > 0 and st.phase_rows:
        lines += format_phase_rows(st.phase_rows[-phases:])
    return "\n".join(lines)


def _transfer_lines(st) -> list[str]:
    import numpy as np

    from herd_core.assembly.parameters import parameter_group, parameter_names
    from herd_core.evolution import alpha_progress

    c, last = st.config, st.last
    a = np.asarray(last["alpha"], dtype=np.float64)
    lines = []
    phase = st.phase if st.phase is not None and st.phase.get("phase") == last["phase"] else None
    where = f"phase {last['phase']} ({last['kind']}, {last['e']} iterations into the phase)"
    if phase is not None and phase.get("target") is not None:
        where += f", towards ‖α‖/‖1‖ {alpha_progress(phase['target']):.3f}"
    lines.append(f"  {where}; {st.phases_done} phases done")
    lines.append(f"  α: ‖α‖/‖1‖ {last['alpha_progress']:.3f}, mean {a.mean():.3f}, "
                 f"{a.min():.2f} to {a.max():.2f} per parameter")
    if c.get("robot") is not None:
        try:
            names = parameter_names(c["robot"])
        except ValueError:
            names = ()
        if len(names) == a.size:
            groups: dict[str, list[float]] = {}
            for name, v in zip(names, a, strict=True):
                groups.setdefault(parameter_group(name), []).append(float(v))
            lines.append("  group means: " + ", ".join(f"{g} {np.mean(v):.2f}"
                                                        for g, v in groups.items()))
            behind = lagging_parameters(names, a)
            if behind:
                lines.append("  furthest behind: " + ", ".join(f"{n} {v:.2f}" for n, v in behind))
    estimated = sum(r["jacobian"] for r in st.phase_rows)
    if estimated:
        zero = sum(r["jacobian_zero"] for r in st.phase_rows)
        lines.append(f"  Jacobians: {estimated} estimated, {zero} of them 0 (every rollout "
                     f"returned the same; see --jacobian-redraws)")
    t = st.trend
    if t is not None and st.state != "finished":
        since = " since the fork" if st.fork is not None and t["iterations"] <= last["e"] else ""
        lines.append(f"  this phase{since}, its first → last {t['window']:,} iterations: evaluations "
                     f"({_evaluation_kind(c)}) {_cell(t['evaluations_first'], '.2f')} → "
                     f"{_cell(t['evaluations_last'], '.2f')}, training batches (sampled) "
                     f"{_cell(t['batches_first'], '.2f')} → {_cell(t['batches_last'], '.2f')}")
    return lines


def lagging_parameters(names, alpha, count: int = 3, gap: float = 0.05
                       ) -> list[tuple[str, float]]:
    """Up to ``count`` parameters at least ``gap`` below the mean α, lowest first: the ones a
    DEPS run is leaving behind (none on REvolveR's diagonal)."""
    import numpy as np

    a = np.asarray(alpha, dtype=np.float64)
    order = [int(i) for i in np.argsort(a, kind="stable")[:count]]
    return [(names[i], float(a[i])) for i in order if a[i] <= a.mean() - gap]


def _evaluation_kind(config: dict) -> str:
    return "deterministic" if config.get("eval_deterministic", True) else "stochastic"


def _settings_at(st, record: dict) -> dict:
    """The run's settings when ``record`` was written: in a fork, a record from before the
    fork step was written by the parent, under the settings the fork changed (and so on up a
    chain of forks)."""
    settings, f, step = dict(st.config), st.fork, int(record.get("step", 0))
    while f is not None and step < int(f.get("step", 0)):
        settings.update({k: old for k, (old, _) in f.get("changed", {}).items()})
        f = f.get("parent_fork")
    return settings


def _count_lines(st, lines: list[str], transfer: bool) -> None:
    import numpy as np

    from herd_core.evaluation import logged_rate_text

    last = st.last
    ev = st.last_evaluation
    if ev is not None:
        at = _settings_at(st, ev)
        kind = _evaluation_kind(at)
        # a final confirmation's record says its own count; the final phase passes at
        # target_success, every other phase at q
        episodes = ev.get("episodes", at.get("eval_episodes"))
        bar = (f"target_success = {at.get('target_success')}"
               if str(ev.get("kind", "")).startswith("final") else f"q = {at.get('q')}")
        how = f"{episodes} {kind} episodes; {bar}" if transfer else kind
        # a 24-episode pass of q = 0.667 is compatible with a policy that succeeds half the time
        count = logged_rate_text(ev["success_rate"], episodes if transfer else None)
        lines.append(f"  last evaluation: success {ev['success_rate']:.3f}"
                     f"{f' = {count}' if count else ''} ({ev['kind']}, {how})")
    lines.append(f"  {last['train_iters']:,} NPG iterations, {last['sim_episodes']:,} simulation "
                 f"episodes ({last.get('evaluations', 0):,} evaluations), "
                 f"{last['env_steps']:,} env steps, {_duration(float(last['wall_time']))} of run time")
    r = st.recent
    if r is None:
        return
    text = (f"  recently, per hour of run time: {r['train_iters']:,.0f} iterations, "
            f"{r['sim_episodes']:,.0f} episodes")
    if "distance" not in r:
        lines.append(text)
        return
    lines.append(text + f", ‖1 − α‖ {'down' if r['distance'] >= 0 else 'up'} "
                        f"{abs(r['distance']):.3f}")
    left = float(np.linalg.norm(1.0 - np.asarray(last["alpha"], dtype=np.float64)))
    if st.state != "finished" and left > 0 and r["distance"] > 0:
        lines.append(f"  at that pace α reaches 1 in about {_duration(3600 * left / r['distance'])}"
                     " more run time (then the target's own training)")


def _status_run(args: argparse.Namespace) -> int:
    from herd_core.runs import run_status

    for i, path in enumerate(args.runs):
        try:
            st = run_status(path)
        except (FileNotFoundError, ValueError) as e:
            raise CLIError(str(e)) from None
        if args.json:
            print(json.dumps(st.to_json(args.phases)))
        else:
            print(("\n" if i else "") + format_status(st, args.phases))
    return 0


# -- compare ------------------------------------------------------------------------------------
def _fractions(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or any(not 0.0 < v <= 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"expected numbers in (0, 1], got {text!r}")
    return values


def _compare_arguments(p: argparse.ArgumentParser) -> None:
    from herd_core.runs import MILESTONES

    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="transfer run folder(s)")
    p.add_argument("--at", type=_fractions, default=MILESTONES, metavar="A,A,...",
                   help="values of ‖α‖/‖1‖ to report (default "
                        + ",".join(f"{a:g}" for a in MILESTONES) + ")")
    p.add_argument("--json", action="store_true", help="one JSON object per run, one per line")


def _compare_run(args: argparse.Namespace) -> int:
    from herd_core.runs import progress_milestones, run_status

    table = []
    for path in args.runs:
        try:
            st = run_status(path)
            rows = progress_milestones(st.metrics, args.at)
        except (FileNotFoundError, ValueError) as e:
            raise CLIError(f"{path}: {e}") from None
        c = st.config
        table.append((Path(path).resolve().name, f"{c.get('method')}, {st.state}", rows, st))
        if args.json:
            print(json.dumps({"run": str(path), "state": st.state, "method": c.get("method"),
                              "milestones": dict(zip(map(str, args.at), rows, strict=True)),
                              "result": st.result}))
    if args.json:
        return 0
    width = max(30, *(len(name) + 2 for name, *_ in table))
    print("         " + "".join(f"{name:>{width}}" for name, *_ in table))
    print("‖α‖/‖1‖  " + "".join(f"{how:>{width}}" for _, how, *_ in table))
    for i, a in enumerate(args.at):
        cells = []
        for *_, rows, _ in table:
            r = rows[i]
            cells.append("-" if r is None else
                         f"{r['sim_episodes']:,} eps {r['train_iters']:,} it "
                         f"{float(r['wall_time']) / 3600:.2f} h")
        print(f"{a:>7g}  " + "".join(f"{c:>{width}}" for c in cells))
    print("(episodes and NPG iterations when the run first reached each ‖α‖/‖1‖, and its run "
          "time; the paper's metric is the cost of reaching α = 1 with the target's success)")
    for name, _, _, st in table:
        if st.result is not None:
            r = st.result
            print(f"{name}: finished, {r.get('sim_episodes', 0):,} episodes, "
                  f"{r.get('train_iters', 0):,} iterations, success {r.get('success_rate')}")
    return 0


Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]
COMMANDS: dict[str, Command] = {
    "transfer": ("transfer a policy from the source robot to a target robot",
                 _transfer_arguments, _transfer_run),
    "fork": ("branch a stopped transfer run at its last checkpoint into a new folder, with "
             "changed settings", _fork_arguments, _fork_run),
    "eval": ("success rate of a policy on one robot F(alpha)", _eval_arguments, _eval_run),
    "sweep": ("success of a policy with one evolution parameter at a time moved from a base "
              "robot", _sweep_arguments, _sweep_run),
    "export": ("write the robot F(alpha) as a standalone MJCF file", _export_arguments, _export_run),
    "status": ("where transfer runs stand: state, phase, alpha, success, episodes, iterations",
               _status_arguments, _status_run),
    "compare": ("what transfer runs paid to get how far: episodes, iterations and run time at "
                "each value of ‖α‖/‖1‖", _compare_arguments, _compare_run),
    # (help, add_arguments, run) from a stdlib-only module: torch loads when the command runs
    "expert": __import__("herd_core.expert_cli", fromlist=["COMMAND"]).COMMAND,
}


def build_parser(commands: dict[str, Command] | None = None) -> argparse.ArgumentParser:
    commands = COMMANDS if commands is None else commands
    parser = argparse.ArgumentParser(prog="herd", description=(__doc__ or "herd").splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_text, add_arguments, _) in commands.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None, commands: dict[str, Command] | None = None) -> int:
    """The headless commands; the ``herd`` script (:mod:`app.command`) adds the explorer's."""
    commands = COMMANDS if commands is None else commands
    parser = build_parser(commands)
    args = parser.parse_args(argv)
    from herd_core.mujoco_warnings import route_mujoco_warnings

    route_mujoco_warnings()
    try:
        code = commands[args.command][2](args)
        sys.stdout.flush()   # inside the try: a closed pipe surfaces here, not at exit
        return code
    except CLIError as e:
        print(f"herd: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader went away (``herd status RUN | head``): stop quietly, as Unix tools do; point
        # stdout at /dev/null so that the interpreter's final flush does not raise again
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
