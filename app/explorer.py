"""The evolution explorer: α sliders, policy replay, DEPS and run inspection in one viser page.

Threads, and who may touch what (viser runs sync GUI callbacks concurrently in a pool):

* **GUI callbacks** only record what was asked (a slider's value under ``_alpha_lock``) and
  enqueue a command for the simulation thread; none of them touches the env or the scene.
* **The simulation thread** (:class:`app.viewer.Viewer`) owns the env (``MjModel``/``MjData``),
  the scene and the replay: it applies α (``env.set_alpha`` + node rescaling), steps the
  policy in real time, and writes the page's outputs.
* **The job thread** (:class:`app.jobs.JobRunner`) owns a ``herd_core.sampler.Sampler`` with
  environments of its own; it estimates Jacobians and trains, and posts its progress and
  results back to the simulation thread.

Slider events are coalesced: a callback writes the new value into the shared target α and
enqueues an "apply" only if none is pending; the apply reads the latest target. So a burst
of events from several tabs costs one ``set_alpha`` per frame at most, and when the events
stop, ``env.alpha``, the target and the sliders agree (see ``tests/test_explorer.py``).
"""

from __future__ import annotations

import contextlib
import html
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import viser
from viser import uplot

from app.camera import aim_initial_camera
from app.jobs import JobRunner
from app.morph import MeshMorph, collision_standins, rigid_mesh_geoms, summarize
from app.plots import signed_bars
from app.replay import Replay, check_policy_fits, load_policy_file
from app.runview import RunView, load_run
from app.scene import MujocoScene, SceneConfig
from app.viewer import Viewer, ViewerConfig
from app.work import (
    DepsSettings,
    IterationStats,
    JacobianResult,
    Trainer,
    TrainSettings,
    estimate_jacobian_job,
    zero_policy,
)
from herd_core.control import DEFAULT_IK_MAX_STEP
from herd_core.runs import config_ik_max_step

_GROUP_COLORS = ("#1971c2", "#e8590c", "#2f9e44", "#9c36b5", "#f08c00", "#0c8599", "#c2255c",
                 "#5c940d", "#495057", "#364fc7")


@dataclass(frozen=True)
class ExplorerConfig:
    """What the explorer opens and how its background work is sized."""

    task: str = "door"
    robot: str = "sawyer"
    policy: Path | None = None        # DAPG pickle or herd .npz, replayed from the start
    run: Path | None = None           # a transfer run folder to inspect
    seed: int = 0
    slider_step: float = 0.01
    # the robot arm controller's step limit (herd_core.control); a loaded run brings its own
    ik_max_step: float = DEFAULT_IK_MAX_STEP
    deps: DepsSettings = field(default_factory=DepsSettings)
    train: TrainSettings = field(default_factory=TrainSettings)
    # Rollout processes of the job thread's sampler: 1 keeps the page responsive on two
    # cores (a process of its own, no GIL shared with the replay); 0 runs in-process (tests).
    sampler_workers: int = 1
    envs_per_worker: int = 4
    run_follow_s: float = 10.0        # how often "follow the run" looks for new records
    viewer: ViewerConfig = field(default_factory=lambda: ViewerConfig(title="herd explorer"))
    scene: SceneConfig = field(default_factory=SceneConfig)


class Explorer:
    """The explorer on one viser server. Build, :meth:`start`, :meth:`stop`."""

    def __init__(self, server: viser.ViserServer, config: ExplorerConfig | None = None, *,
                 env: Any = None, owns_server: bool = False) -> None:
        import herd_core

        self.config = cfg = config or ExplorerConfig()
        self.server = server
        self.env = env if env is not None else herd_core.make_env(
            cfg.task, cfg.robot, seed=cfg.seed, ik_max_step=cfg.ik_max_step)
        self._ik_max_step = self.env.ik_max_step   # what the job thread's sampler must use
        self.space = self.env.space
        model = self.env.model
        self.morph = MeshMorph(model, self.space)
        self.scene = MujocoScene(server, model, cfg.scene, exclude=collision_standins(model),
                                 rigid_meshes=rigid_mesh_geoms(model, self.space,
                                                               self.morph.scaled_geoms))
        self.scene.refresh_shapes(model, self.morph.scale(model))
        self.replay = Replay(self.env, seed=cfg.seed)
        server.gui.configure_theme(control_width="medium",
                                   show_share_button=False)
        self.viewer = Viewer(model, self.env.data, server, step_fn=self._step,
                             reset_fn=self._reset, config=cfg.viewer, scene=self.scene,
                             owns_server=owns_server)
        aim_initial_camera(self.server, self.env)
        self.jobs = JobRunner()
        self._sampler: Any = None  # job thread only
        self._trainer: Trainer | None = None
        self._jacobian: JacobianResult | None = None
        self._jacobian_count = 0
        self._curve: list[IterationStats] = []
        self.run: RunView | None = None
        self.last_error: str | None = None
        # "follow the run": a thread of its own reads the folder (metrics.jsonl grows to
        # megabytes in a long run) and hands the result to the simulation thread
        self._follow_stop = threading.Event()
        self._follow_thread = threading.Thread(target=self._follow_loop, name="herd-run-follow",
                                               daemon=True)

        # The target α the sliders ask for; see the module docstring.
        self._alpha_lock = threading.Lock()
        self._alpha_target = self.env.alpha.copy()
        self._apply_pending = False
        self._applied_version = 0
        self._syncing = threading.local()  # set while this thread writes slider values

        self._build_gui()
        self._refresh_summary()
        # What the config asked for and could not be opened; the page shows each too, and
        # serve_explorer(strict=True) turns them into an error before the URL is printed.
        self.startup_errors: list[str] = []
        if cfg.policy is not None and not self._load_policy(cfg.policy):
            self.startup_errors.append(f"policy {cfg.policy}: {self.last_error}")
        if cfg.run is not None and not self._load_run(cfg.run):
            self.startup_errors.append(f"run {cfg.run}: {self.last_error}")

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> Explorer:
        self.viewer.start()
        self._follow_thread.start()
        return self

    def stop(self) -> None:
        self._follow_stop.set()
        self.jobs.stop()
        if self._sampler is not None and not self.jobs.thread.is_alive():
            with contextlib.suppress(Exception):
                self._sampler.close()
            self._sampler = None
        self.viewer.stop()

    def wait(self) -> None:
        try:
            self.viewer.wait()
        finally:
            self.stop()

    def __enter__(self) -> Explorer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def call(self, fn: Callable[[], Any], timeout: float | None = 10.0) -> Any:
        """Run ``fn`` on the simulation thread and wait (tests, scripts)."""
        return self.viewer.call(fn, timeout)

    def settle(self, timeout: float = 10.0) -> None:
        """Wait until every command enqueued so far (and any apply they scheduled) ran."""
        deadline = time.perf_counter() + timeout
        while True:
            self.call(lambda: None, timeout)
            with self._alpha_lock:
                pending = self._apply_pending
            if not pending or time.perf_counter() > deadline:
                return

    def wait_for_jobs(self, timeout: float = 120.0) -> bool:
        """Wait until no background job is queued or running and its result is shown."""
        deadline = time.perf_counter() + timeout
        self.settle()
        while self.jobs.busy is not None:
            if time.perf_counter() > deadline:
                return False
            time.sleep(0.05)
        self.settle()  # the job's on_done enqueued the result display
        return True

    # -- simulation thread: hooks ------------------------------------------------------------
    def _step(self, model: Any, data: Any) -> None:
        episode = self.replay.episode
        self.replay.step()
        if self.replay.t % 10 == 0 or self.replay.episode != episode:
            self.replay_md.content = self.replay.markdown()

    def _reset(self, model: Any, data: Any) -> None:
        self.replay.new_episode()
        self.replay_md.content = self.replay.markdown()

    def _enqueue(self, fn: Callable[[], Any]) -> None:
        """From any thread: run ``fn`` on the simulation thread (dropped once stopped)."""
        with contextlib.suppress(RuntimeError):
            self.viewer.submit(fn)

    # -- α ---------------------------------------------------------------------------------------
    @property
    def alpha_target(self) -> np.ndarray:
        with self._alpha_lock:
            return self._alpha_target.copy()

    @contextlib.contextmanager
    def _writing_sliders(self) -> Iterator[None]:
        self._syncing.active = True
        try:
            yield
        finally:
            self._syncing.active = False

    def _on_slider(self, i: int, handle: viser.GuiSliderHandle) -> None:
        """GUI callback: record the slider's value and schedule one apply."""
        if getattr(self._syncing, "active", False):
            return  # our own write (set_all), already in the target
        with self._alpha_lock:
            # Read the handle inside the lock: set_all writes handles under it, so the
            # target always ends equal to the slider's final value.
            self._alpha_target[i] = float(np.clip(handle.value, 0.0, 1.0))
            schedule = not self._apply_pending
            self._apply_pending = True
        if schedule:
            self._enqueue(self._apply_alpha)

    def set_all(self, alpha: np.ndarray | float) -> None:
        """Simulation thread: make α (vector or a·1) the target, sliders included, and apply."""
        a = np.clip(self.space.validate(alpha), 0.0, 1.0)
        with self._alpha_lock, self._writing_sliders():
            self._alpha_target[:] = a
            for i, name in enumerate(self.space.names):
                self.sliders[name].value = float(a[i])
            self._apply_pending = True
        self._apply_alpha()

    def _apply_alpha(self) -> None:
        """Simulation thread: switch the robot to the latest target and rescale the nodes."""
        with self._alpha_lock:
            a = self._alpha_target.copy()
            self._apply_pending = False
        if not np.array_equal(a, self.env.alpha):
            self.env.set_alpha(a)  # includes mj_forward: body offsets moved with α
            # New poses and new scales in one atomic frame, or the client could draw a
            # rescaled part at its old place for one frame.
            with self.server.atomic():
                self.scene.update(self.env.data)
                self.scene.refresh_shapes(self.env.model, self.morph.scale(self.env.model))
            self._applied_version += 1
        self._refresh_summary()

    def _refresh_summary(self) -> None:
        a = self.env.alpha
        self.summary_md.content = summarize(self.space, a).markdown()
        with self._writing_sliders():
            self.progress_slider.value = float(np.round(a.mean(), 4))
        if self._jacobian is not None:
            stale = not np.array_equal(self._jacobian.alpha, a)
            self.step_button.disabled = stale
            if stale:
                self.step_button.hint = "α moved since the estimate: estimate again"

    # -- policy ------------------------------------------------------------------------------
    def _load_policy(self, path: str | Path, label: str | None = None) -> bool:
        """Simulation thread: load, check and replay a policy; False (and a page error) if not."""
        try:
            policy = load_policy_file(path)
            check_policy_fits(policy, self.replay.obs_dim, self.replay.act_dim,
                              self.config.task)
            self.replay.set_policy(policy, label or Path(path).name)
        except ValueError as e:
            self._error("Policy not loaded", str(e), self.policy_md)
            return False
        self.last_error = None
        self.policy_md.content = (f"replaying **{label or Path(path).name}** "
                                  f"({policy.obs_dim} → {policy.act_dim}, hidden "
                                  f"{policy.hidden_sizes})")
        self.replay_md.content = self.replay.markdown()
        self._trainer = None
        return True

    def _error(self, title: str, message: str, where: Any) -> None:
        """Show an error in the page (a panel's markdown and a notification per tab)."""
        self.last_error = message
        where.content = f"**{title}:** {message}"
        for client in self.server.get_clients().values():
            with contextlib.suppress(Exception):
                client.add_notification(title, message, color="red", auto_close_seconds=10.0)

    # -- run folder --------------------------------------------------------------------------
    def _load_run(self, path: str | Path) -> bool:
        try:
            run = load_run(path)
            cfg = self.config
            if str(run.config.get("kind", "")).startswith("herd-expert"):
                raise ValueError(f"{run.path} is an expert run (herd expert), which has no "
                                 "evolution phases; load its policy.npz (or a checkpoint's "
                                 "policy file) in the Policy tab to replay it")
            ran = (run.config.get("task"), run.config.get("robot"))
            if ran != (cfg.task, cfg.robot):
                raise ValueError(f"the run is {ran[0]} on {ran[1]}; this explorer shows "
                                 f"{cfg.task} on {cfg.robot} (start it with --task {ran[0]} "
                                 f"--robot {ran[1]})")
            if run.phases and run.phase_alpha(0).size != self.space.dim:
                raise ValueError(f"the run's α has {run.phase_alpha(0).size} entries, the "
                                 f"{self.config.robot} evolution has {self.space.dim}")
        except (OSError, ValueError) as e:
            self._error("Run not loaded", str(e), self.run_md)
            return False
        if self.alpha_plot is not None:
            self.alpha_plot.remove()
        with self.run_folder:
            self.alpha_plot = self.server.gui.add_uplot(
                data=(np.zeros(1), *(np.zeros(1) for _ in self.space.groups)),
                series=(uplot.Series(label="phase"),
                        *(uplot.Series(label=g, stroke=_GROUP_COLORS[k % len(_GROUP_COLORS)])
                          for k, g in enumerate(self.space.groups))),
                title="α per group over phases", aspect=1.4, order=self._run_plot_order)
        # replay, estimates and training on the run's robots use the arm controller it ran with
        self._set_ik_max_step(config_ik_max_step(run.config))
        with self._writing_sliders():
            self.ik_number.value = self._ik_max_step
        self._show_run(run)
        if len(run):
            self._show_phase(len(run) - 1)
        return True

    def _set_ik_max_step(self, value: float) -> None:
        """Simulation thread: the arm step limit of the replay's env and, from the next job on,
        of the job thread's sampler."""
        self.env.ik_max_step = value   # validates
        self._ik_max_step = self.env.ik_max_step

    def _on_ik_max_step(self, _: Any) -> None:
        if getattr(self._syncing, "active", False):
            return
        value = float(self.ik_number.value)

        def apply() -> None:
            try:
                self._set_ik_max_step(value)
            except ValueError as e:
                self._error("Arm step limit not set", str(e), self.summary_md)

        self._enqueue(apply)

    def _show_run(self, run: RunView) -> None:
        """Simulation thread: the run's summary, curves and phase range (not its robot)."""
        self.run = run
        self.run_md.content = run.markdown()
        x, groups = run.alpha_path(self.space.groups, self.space.names)
        if self.alpha_plot is not None and x.size:
            self.alpha_plot.data = (x, *groups.values())
        ex, ey = run.success_curve()
        self.run_success_plot.data = (ex, ey) if ex.size else (np.zeros(1), np.zeros(1))
        n = len(run)
        self.phase_slider.max = max(n - 1, 1)
        self.phase_slider.disabled = n == 0
        self.snap_button.disabled = n == 0

    def _follow_loop(self) -> None:
        """Follow thread: while "follow the run" is on, re-read the loaded run when its files
        change. The robot and the replay stay as they are; the phase slider reaches the new
        phases."""
        seen: tuple[Path, tuple[int, ...]] | None = None
        while not self._follow_stop.wait(self.config.run_follow_s):
            run = self.run
            if run is None or not self.follow_box.value:
                seen = None
                continue
            try:
                stats = [(run.path / name).stat() for name in ("metrics.jsonl", "phases")]
                stamp = tuple(x for s in stats for x in (s.st_mtime_ns, s.st_size))
                if seen == (run.path, stamp):
                    continue
                fresh = load_run(run.path, previous=run)   # parses only new records
            except (OSError, ValueError):
                continue       # a folder being replaced or removed: try again next time
            seen = (run.path, stamp)
            self._enqueue(lambda fresh=fresh: self._show_followed(fresh))

    def _show_followed(self, fresh: RunView) -> None:
        if self.run is not None and self.run.path == fresh.path:  # not replaced meanwhile
            self._show_run(fresh)

    def _show_phase(self, i: int, *, robot: bool = True) -> None:
        """Simulation thread: phase ``i``'s numbers, Jacobian and (optionally) robot/policy."""
        run = self.run
        if run is None or not len(run):
            return
        i = int(np.clip(i, 0, len(run) - 1))
        with self._writing_sliders():
            self.phase_slider.value = i
        self.phase_md.content = run.phase_markdown(i)
        j = run.phase_jacobian(i)
        note = run.phase_jacobian_note(i)
        self.phase_bars.content = ("<i>this phase has no Jacobian (check passed or REvolveR)</i>"
                                   if j is None else
                                   (f"<i>{html.escape(note)}</i>" if note else "")
                                   + signed_bars(self.space.names, j, title=f"J of phase {i}"))
        if robot:
            self.set_all(run.phase_alpha(i))
            policy = run.phase_policy(i)
            if policy is not None and self.phase_policy_box.value:
                untrained = run.phase_untrained(i)
                self._load_policy(policy, label=f"{run.path.name} phase {i}"
                                  + (" (the untrained expert)" if untrained else ""))

    # -- DEPS ---------------------------------------------------------------------------------
    def _deps_settings(self) -> DepsSettings:
        return DepsSettings(n_perturbations=int(self.n_number.value),
                            radius=float(self.radius_number.value),
                            xi=float(self.xi_number.value), lam=float(self.lam_number.value),
                            episodes=int(self.episodes_number.value),
                            horizon=int(self.horizon_number.value),
                            reward=str(self.reward_dropdown.value),
                            redraws=int(self.redraws_number.value),
                            deterministic=self.config.deps.deterministic,
                            mode=self.config.deps.mode)

    def _ensure_sampler(self) -> Any:
        """Job thread: the sampler, built on first use (a few seconds: it compiles models)."""
        if self._sampler is not None and self._sampler.ik_max_step != self._ik_max_step:
            self._sampler.close()   # a run with another arm controller was loaded since
            self._sampler = None
        if self._sampler is None:
            from herd_core.sampler import Sampler

            self._post_progress(0.0, "starting the rollout workers (first job only: they "
                                     "compile their own models)...")
            self._sampler = Sampler(self.config.task, self.config.robot,
                                    workers=self.config.sampler_workers, seed=self.config.seed,
                                    envs_per_worker=self.config.envs_per_worker,
                                    ik_max_step=self._ik_max_step)
        return self._sampler

    def _chunk(self) -> int:
        return max(1, max(self.config.sampler_workers, 1) * self.config.envs_per_worker)

    def _start_jacobian(self) -> None:
        """Simulation thread: snapshot α and the policy, hand the estimate to the job thread."""
        alpha = self.env.alpha
        policy = self.replay.policy or zero_policy(self.replay.obs_dim, self.replay.act_dim)
        try:
            settings = self._deps_settings()
            if settings.n(self.space.dim) < self.space.dim:
                raise ValueError(f"n = {settings.n(self.space.dim)} perturbations is fewer "
                                 f"than D = {self.space.dim}")
        except (TypeError, ValueError) as e:
            self._error("Cannot estimate", str(e), self.deps_md)
            return
        self._jacobian_count += 1
        seed = self.config.seed * 1_000_003 + self._jacobian_count

        def job(report: Callable[[float, str], None], check: Callable[[], None]
                ) -> JacobianResult:
            sampler = self._ensure_sampler()
            return estimate_jacobian_job(sampler, policy.copy(), alpha, settings, seed,
                                         report, check, chunk=self._chunk())

        if not self._submit_job("jacobian", job, self._jacobian_done, self.deps_md):
            return
        n = settings.n(self.space.dim)
        self.deps_md.content = (f"estimating J at mean α = {alpha.mean():.3f}: {n} perturbed "
                                f"robots + 1, {settings.episodes} episode(s) each, "
                                f"{settings.horizon} steps, {settings.reward} reward...")

    def _post_progress(self, fraction: float, text: str) -> None:
        def show() -> None:
            self.job_bar.value = float(np.clip(100.0 * fraction, 0.0, 100.0))
            self.job_text.content = text

        self._enqueue(show)

    def _submit_job(self, name: str, job: Callable[..., Any],
                    done: Callable[[Any, BaseException | None], None], where: Any) -> bool:
        """Simulation thread: hand ``job`` to the job thread (``done`` comes back here), lock
        the job buttons and reset the bar; False, with a message at ``where``, if busy."""
        if not self.jobs.submit(name, job, on_progress=self._post_progress,
                                on_done=lambda r, e: self._enqueue(lambda: done(r, e))):
            self._error("Busy", f"wait for the running job ({self.jobs.busy}) to finish", where)
            return False
        self._set_job_buttons(True)
        self.job_bar.value = 0.0
        self.job_bar.animated = True
        return True

    def _job_finished(self, failed: str, ok: bool, error: BaseException | None,
                      where: Any) -> bool:
        """Simulation thread: a job ended; buttons and bar back, its error shown. True if ok."""
        self._set_job_buttons(False)
        self.job_bar.animated = False
        if error is not None or not ok:
            self.job_bar.value = 0.0
            self._error(failed, f"{type(error).__name__}: {error}", where)
            return False
        self.job_bar.value = 100.0
        return True

    def _jacobian_done(self, result: JacobianResult | None, error: BaseException | None) -> None:
        ok = self._job_finished("Jacobian failed", result is not None, error, self.deps_md)
        if not ok or result is None:
            return
        self._jacobian = result
        names = self.space.names
        self.jacobian_bars.content = signed_bars(
            names, result.J, title=f"J = dρ/dα ({result.episodes} episodes)")
        self.step_bars.content = signed_bars(
            names, result.l, title="proposed step l", reference=result.straight,
            reference_label="straight line to the target, same length")
        angle = "undefined" if result.angle is None else f"{result.angle:.1f}°"
        top = np.argsort(-np.abs(result.J))[:3]
        sets = f" ({result.draws} scene sets)" if result.draws > 1 else ""
        if not result.J.any():
            first = (f"**J = 0**: all {result.rho.size + 1} rollouts returned "
                     f"{result.rho0:.3g}{sets}, so the step goes straight at the target; "
                     "raise *redraws if flat*, the episodes or the steps, or use the dense "
                     "reward")
        else:
            first = (f"‖J‖ = {np.linalg.norm(result.J):.3g}, ρ₀ = {result.rho0:.3g}{sets}; "
                     "strongest: " + ", ".join(f"{names[i]} ({result.J[i]:+.3g})" for i in top))
        self.deps_md.content = (
            first + f"  \n‖l‖ = {np.linalg.norm(result.l):.3f}, angle to the straight line "
            f"**{angle}**; {result.wall_time:.1f} s")
        self.step_button.disabled = not np.array_equal(result.alpha, self.env.alpha)
        self.step_button.hint = "α ← clip(α + l)"

    def _set_job_buttons(self, disabled: bool) -> None:
        for button in (self.jacobian_button, self.train_button, self.sweep_button):
            button.disabled = disabled

    def _start_sweep(self) -> None:
        """Simulation thread: one-at-a-time sensitivity of the replayed policy around α."""
        from herd_core.evaluation import sweep_parameters

        alpha = self.env.alpha
        policy = (self.replay.policy or zero_policy(self.replay.obs_dim,
                                                    self.replay.act_dim)).copy()
        value, episodes = float(self.sweep_value_number.value), int(self.sweep_episodes_number.value)
        cfg = self.config
        # as the Replay tab plays it: sampled actions show what costs the policy its tolerance
        # of its own exploration noise, which is all a sparse-reward training batch sees
        deterministic = self.replay.deterministic

        def job(report: Callable[[float, str], None], check: Callable[[], None]) -> Any:
            sampler = self._ensure_sampler()

            def progress(fraction: float) -> None:
                check()
                report(fraction, f"sweep: {fraction:.0%} of {self.space.dim + 1} robots")

            return sweep_parameters(policy, cfg.task, cfg.robot, alpha, value,
                                    episodes=episodes, seed=cfg.seed, sampler=sampler,
                                    horizon=cfg.deps.horizon, ik_max_step=sampler.ik_max_step,
                                    deterministic=deterministic, progress=progress)

        if not self._submit_job("sweep", job, self._sweep_done, self.sweep_md):
            return
        self.sweep_md.content = (f"sweeping at mean α = {alpha.mean():.3f}: {self.space.dim} "
                                 f"robots + the base, {episodes} episode(s) each, "
                                 f"{'mean' if deterministic else 'sampled'} actions...")

    def _sweep_done(self, result: Any, error: BaseException | None) -> None:
        from herd_core.evaluation import logged_rate_text

        ok = self._job_finished("Sweep failed", result is not None, error, self.sweep_md)
        if not ok or result is None:
            return
        change = result.success - result.base_success
        self.sweep_bars.content = signed_bars(
            result.names, change, value_format="{:+.0%}",
            title=f"success change with one parameter at {result.value:g}")
        worst = np.argsort(change, kind="stable")[:3]
        self.sweep_md.content = (
            f"base robot: success **{result.base_success:.0%}** "
            f"({logged_rate_text(result.base_success, result.episodes)}; "
            f"{result.episodes} episodes per robot, "
            f"{'mean' if result.deterministic else 'sampled'} actions); most harmful: "
            + ", ".join(f"{result.names[i]} ({result.success[i]:.0%})" for i in worst))

    def _take_step(self) -> None:
        r = self._jacobian
        if r is None:
            return
        if not np.array_equal(r.alpha, self.env.alpha):
            self._error("Step not taken", "α moved since the Jacobian was estimated; "
                        "estimate it again", self.deps_md)
            return
        self.set_all(r.next_alpha)
        self.deps_md.content += f"  \nstep taken: mean α = {self.env.alpha.mean():.3f}"

    def _start_training(self) -> None:
        """Simulation thread: train the replayed policy at the current α for k iterations."""
        if self.jobs.busy is not None:  # before touching the trainer a job may be using
            self._error("Busy", f"wait for the running job ({self.jobs.busy}) to finish",
                        self.train_md)
            return
        alpha = self.env.alpha
        k = int(self.k_number.value)
        if k < 1:
            self._error("Cannot train", "k must be at least 1", self.train_md)
            return
        base = self.replay.policy
        if self._trainer is None or base is not self._trainer.policy:
            if base is None:
                from herd_core.policy import GaussianMLPPolicy

                base = GaussianMLPPolicy.random(self.replay.obs_dim, self.replay.act_dim,
                                                seed=self.config.seed)
            self._trainer = Trainer(base, seed=self.config.seed)
            self._curve = []
        trainer = self._trainer
        settings = self.config.train

        def job(report: Callable[[float, str], None], check: Callable[[], None]) -> Trainer:
            sampler = self._ensure_sampler()
            for it in range(k):
                check()
                stats = trainer.iterate(sampler, alpha, settings)
                report((it + 1) / k, f"iteration {it + 1} / {k}: batch success "
                       f"{stats.batch_success:.0%}, evaluation {stats.eval_success:.0%}")
                self._enqueue(lambda s=stats: self._train_point(s))
            return trainer

        if not self._submit_job("training", job, lambda r, e: self._training_done(r, e, alpha),
                                self.train_md):
            return
        self.train_md.content = f"training {k} NPG iterations at mean α = {alpha.mean():.3f}..."

    def _train_point(self, stats: IterationStats) -> None:
        self._curve.append(stats)
        x = np.array([s.iteration for s in self._curve], dtype=np.float64)
        self.success_plot.data = (x, np.array([s.batch_success for s in self._curve]),
                                  np.array([s.eval_success for s in self._curve]))

    def _training_done(self, trainer: Trainer | None, error: BaseException | None,
                       alpha: np.ndarray) -> None:
        ok = self._job_finished("Training failed", trainer is not None, error, self.train_md)
        if not ok or trainer is None:
            return
        label = f"trained {trainer.iterations} its (mean α {alpha.mean():.2f})"
        self.replay.set_policy(trainer.policy, label)
        self.policy_md.content = f"replaying **{label}**"
        from herd_core.evaluation import logged_rate_text

        last = self._curve[-1] if self._curve else None
        ev = ""
        if last is not None:
            count = logged_rate_text(last.eval_success, last.eval_episodes)
            ev = f", last evaluation {last.eval_success:.0%}" + (f" ({count})" if count else "")
        self.train_md.content = (f"done: {trainer.iterations} iterations in total{ev}"
                                 "; the replay now runs the trained policy")

    # -- GUI ---------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        cfg = self.config
        tabs = gui.add_tab_group()
        # Robot: α sliders ------------------------------------------------------------------
        with tabs.add_tab("Robot", viser.Icon.ROBOT):
            self.summary_md = gui.add_markdown("")
            self.progress_slider = gui.add_slider(
                "overall progress", min=0.0, max=1.0, step=cfg.slider_step,
                initial_value=float(self.env.alpha.mean()),
                hint="sets every α_i to this value: α = a·1")
            self.source_button = gui.add_button("Source (α = 0)", icon=viser.Icon.HAND_STOP)
            self.target_button = gui.add_button("Target (α = 1)", icon=viser.Icon.ROBOT)
            self.snap_button = gui.add_button("Snap to run phase", icon=viser.Icon.MAP_PIN,
                                              disabled=True,
                                              hint="the robot of the phase chosen in Run")
            self.ik_number = gui.add_number(
                "arm step limit", self._ik_max_step, min=0.01, max=1.0, step=0.01,
                hint="rad per env step: how far the robot arm controller may move the arm in "
                     "one step (TransferConfig.ik_max_step); a loaded run sets its own")
            self.sliders: dict[str, viser.GuiSliderHandle] = {}
            table = {r["name"]: r for r in self.space.table()}
            alpha = self.env.alpha
            for group, names in self.space.groups.items():
                with gui.add_folder(group, expand_by_default=False):
                    for name in names:
                        row = table[name]
                        i = self.space.names.index(name)
                        s = gui.add_slider(
                            name, min=0.0, max=1.0, step=cfg.slider_step,
                            initial_value=float(alpha[i]),
                            hint=f"{row['description']}: {row['quantity']} "
                                 f"{row['theta_source']:.4g} → {row['theta_target']:.4g}")
                        s.on_update(lambda _, i=i, s=s: self._on_slider(i, s))
                        self.sliders[name] = s
        # Replay ----------------------------------------------------------------------------
        with tabs.add_tab("Replay", viser.Icon.PLAYER_PLAY):
            self.policy_md = gui.add_markdown("no policy: zero actions")
            self.policy_path = gui.add_text("policy file", initial_value=str(cfg.policy or ""),
                                            hint="a herd .npz checkpoint or a DAPG .pickle")
            self.load_policy_button = gui.add_button("Load policy", icon=viser.Icon.FILE_IMPORT)
            self.upload_button = gui.add_upload_button("Upload policy", icon=viser.Icon.UPLOAD)
            self.deterministic_box = gui.add_checkbox("deterministic", True,
                                                      hint="mean actions; off: sampled")
            self.new_episode_button = gui.add_button("New episode (new seed)",
                                                     icon=viser.Icon.REFRESH)
            self.replay_md = gui.add_markdown(self.replay.markdown())
        # DEPS ------------------------------------------------------------------------------
        with tabs.add_tab("DEPS", viser.Icon.ROUTE):
            d = cfg.deps
            self.n_number = gui.add_number("perturbations n", d.n(self.space.dim), min=1,
                                           step=1, hint=f"≥ D = {self.space.dim}")
            self.radius_number = gui.add_number("radius", d.radius, min=1e-4, max=0.49,
                                                step=0.005)
            self.xi_number = gui.add_number("step ξ", d.xi, min=1e-4, max=0.49, step=0.005)
            self.lam_number = gui.add_number("λ (attraction)", d.lam, min=0.0, step=0.1)
            self.episodes_number = gui.add_number("episodes per robot", d.episodes, min=1,
                                                  step=1)
            self.horizon_number = gui.add_number("steps per episode", d.horizon, min=1,
                                                 max=200, step=1)
            self.reward_dropdown = gui.add_dropdown("reward", ("dense", "sparse"),
                                                    initial_value=d.reward)
            self.redraws_number = gui.add_number(
                "redraws if flat", d.redraws, min=0, max=10, step=1,
                hint="while all n + 1 returns are equal (J = 0), simulate the same robots on "
                     "up to this many new scene sets (herd transfer --jacobian-redraws)")
            self.jacobian_button = gui.add_button("Estimate Jacobian", icon=viser.Icon.MATH)
            self.job_bar = gui.add_progress_bar(0.0)
            self.job_text = gui.add_markdown("")
            self.deps_md = gui.add_markdown("")
            self.jacobian_bars = gui.add_html("")
            self.step_bars = gui.add_html("")
            self.step_button = gui.add_button("Take step", icon=viser.Icon.ARROW_RIGHT,
                                              disabled=True, hint="estimate J first")
            with gui.add_folder("one parameter at a time", expand_by_default=False):
                self.sweep_value_number = gui.add_number(
                    "moved to", 0.3, min=0.0, max=1.0, step=0.05,
                    hint="each robot of the sweep sets one α component to this value")
                self.sweep_episodes_number = gui.add_number("episodes per robot", 5, min=1,
                                                            step=1)
                self.sweep_button = gui.add_button(
                    "Sweep parameters", icon=viser.Icon.ADJUSTMENTS,
                    hint="success of the replayed policy with one parameter moved at a time")
                self.sweep_md = gui.add_markdown("")
                self.sweep_bars = gui.add_html("")
            self.k_number = gui.add_number("k iterations", cfg.train.iterations, min=1, step=1)
            self.train_button = gui.add_button("Train k iterations", icon=viser.Icon.BARBELL)
            self.train_md = gui.add_markdown("")
            self.success_plot = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1), np.zeros(1)),
                series=(uplot.Series(label="iteration"),
                        uplot.Series(label="batch success", stroke="#868e96"),
                        uplot.Series(label="evaluation", stroke="#2f9e44")),
                title="success rate while training", aspect=1.6,
                scales={"y": uplot.Scale(range=(0.0, 1.0))})
        # Run -------------------------------------------------------------------------------
        with tabs.add_tab("Run", viser.Icon.CHART_LINE):
            self.run_folder = gui.add_folder("run folder")
            with self.run_folder:
                self.run_md = gui.add_markdown("no run loaded")
                self.run_path = gui.add_text("run folder", initial_value=str(cfg.run or ""))
                self.load_run_button = gui.add_button("Load run", icon=viser.Icon.FOLDER_OPEN)
                self.follow_box = gui.add_checkbox(
                    "follow the run", False,
                    hint=f"re-read the folder every {cfg.run_follow_s:g} s while it grows")
                self.phase_slider = gui.add_slider("phase", min=0, max=1, step=1,
                                                   initial_value=0, disabled=True)
                self.phase_policy_box = gui.add_checkbox("replay the phase's policy", True)
                self.phase_md = gui.add_markdown("")
                self.phase_bars = gui.add_html("")
                self.run_success_plot = gui.add_uplot(
                    data=(np.zeros(1), np.zeros(1)),
                    series=(uplot.Series(label="episodes"),
                            uplot.Series(label="success", stroke="#2f9e44")),
                    title="evaluations: success rate vs episodes", aspect=1.6)
                self._run_plot_order = self.run_success_plot.order + 0.5
            self.alpha_plot: viser.GuiUplotHandle | None = None

        # Callbacks: every one only enqueues (see the module docstring). ---------------------
        self.progress_slider.on_update(self._on_progress)
        self.ik_number.on_update(self._on_ik_max_step)
        self.source_button.on_click(lambda _: self._enqueue(lambda: self.set_all(0.0)))
        self.target_button.on_click(lambda _: self._enqueue(lambda: self.set_all(1.0)))
        self.snap_button.on_click(lambda _: self._enqueue(
            lambda: self._show_phase(int(self.phase_slider.value))))
        self.load_policy_button.on_click(
            lambda _: self._enqueue(lambda p=str(self.policy_path.value): self._load_policy(p)))
        self.upload_button.on_upload(self._on_upload)
        self.deterministic_box.on_update(lambda _: self._enqueue(
            lambda v=bool(self.deterministic_box.value): setattr(self.replay, "deterministic",
                                                                  v)))
        self.new_episode_button.on_click(lambda _: self._enqueue(
            lambda: self._reset(None, None)))
        self.jacobian_button.on_click(lambda _: self._enqueue(self._start_jacobian))
        self.step_button.on_click(lambda _: self._enqueue(self._take_step))
        self.train_button.on_click(lambda _: self._enqueue(self._start_training))
        self.sweep_button.on_click(lambda _: self._enqueue(self._start_sweep))
        self.load_run_button.on_click(
            lambda _: self._enqueue(lambda p=str(self.run_path.value): self._load_run(p)))
        self.phase_slider.on_update(self._on_phase)

    def _on_progress(self, _: Any) -> None:
        if getattr(self._syncing, "active", False):
            return
        value = float(self.progress_slider.value)
        self._enqueue(lambda: self.set_all(value))

    def _on_phase(self, _: Any) -> None:
        if getattr(self._syncing, "active", False):
            return
        i = int(self.phase_slider.value)
        self._enqueue(lambda: self._show_phase(i))

    def _on_upload(self, event: Any) -> None:
        upload = event.target.value
        name, content = str(upload.name), bytes(upload.content)

        def load() -> None:
            suffix = Path(name).suffix or ".npz"
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / f"upload{suffix}"
                path.write_bytes(content)
                self._load_policy(path, label=name)

        self._enqueue(load)

def serve_explorer(config: ExplorerConfig | None = None, *, host: str = "127.0.0.1",
                   port: int = 8080, strict: bool = False) -> Explorer:
    """Start a viser server and a running explorer on it; print the URL.

    ``port=0`` lets the OS choose (read it back with ``explorer.server.get_port()``).
    ``strict``: a policy or run in the config that cannot be opened raises ValueError (and
    the server stops) instead of only showing the error in the page.
    """
    server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        explorer = Explorer(server, config, owns_server=True)
        if strict and explorer.startup_errors:
            raise ValueError("; ".join(explorer.startup_errors))
    except BaseException:
        server.stop()
        raise
    explorer.start()
    print(f"herd explorer: http://{host}:{server.get_port()}", flush=True)
    return explorer
