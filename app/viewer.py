"""The viewer loop: one simulation thread owns ``MjData``; everything else sends it commands.

Why a single owner thread: viser runs sync GUI callbacks in a 32-worker thread pool, and two
updates of the same slider can run at the same time (shared/reference/viser-and-mujoco.md
§1.6). So callbacks here never touch ``MjData`` or the scene; they put a callable on a
``queue.Queue`` and the simulation thread runs it between steps. The same door is open to
any other thread through :meth:`Viewer.submit`.

Pacing: the thread keeps a sim-time budget (wall time x speed) and calls ``step_fn`` until
it is spent, measuring how far each call advanced ``data.time`` (an env step with
frame_skip advances several timesteps). Stepping stops at a one-frame deadline so that a
slow ``step_fn`` lowers the real-time factor instead of the frame rate. Frames go to the
scene at most ``frame_rate`` times a second and only when the state changed.
"""

from __future__ import annotations

import math
import queue
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, TypeVar

import mujoco
import numpy as np
import viser

from app.scene import MujocoScene, SceneConfig

T = TypeVar("T")
StepFn = Callable[[mujoco.MjModel, mujoco.MjData], Any]
ResetFn = Callable[[mujoco.MjModel, mujoco.MjData], Any]

# A wall-clock gap longer than this (debugger, suspended laptop) is not caught up on.
_MAX_TICK_S = 0.1


@dataclass(frozen=True)
class ViewerConfig:
    """Loop and GUI settings."""

    frame_rate: float = 60.0  # most scene pushes per second
    speed: float = 1.0  # sim seconds per wall second
    min_speed: float = 0.1
    max_speed: float = 4.0
    start_paused: bool = False
    status_rate: float = 2.0  # status text refreshes per second
    set_camera: bool = True  # aim the initial camera at the model's extent
    title: str = "herd"


def _default_reset(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)


class Viewer:
    """Runs ``step_fn(model, data)`` at real-time pace on its own thread and shows the result.

    Build it, :meth:`start` it, :meth:`stop` it. ``model``/``data`` belong to the simulation
    thread from :meth:`start` on; read or change them only inside :meth:`submit`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        server: viser.ViserServer,
        *,
        step_fn: StepFn | None = None,
        reset_fn: ResetFn | None = None,
        config: ViewerConfig | None = None,
        scene_config: SceneConfig | None = None,
        scene: MujocoScene | None = None,
        owns_server: bool = False,
    ) -> None:
        """``scene``: an already built scene of ``model`` on ``server`` (the explorer builds
        its own, with collision stand-ins excluded and rigid meshes merged); by default the
        viewer builds one from ``scene_config``."""
        self.model = model
        self.data = data
        self.server = server
        self.config = config or ViewerConfig()
        self._step_fn: StepFn = step_fn or mujoco.mj_step
        self._reset_fn: ResetFn = reset_fn or _default_reset
        self._owns_server = owns_server

        self._commands: queue.Queue[tuple[Callable[[], Any], Future[Any]]] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="herd-sim", daemon=True)
        self._started = False

        # Loop state: written only by the simulation thread once it runs.
        self._paused = self.config.start_paused
        self._speed = float(self.config.speed)
        self._budget = 0.0
        self._dirty = True
        self._capped = False
        self._error: str | None = None
        self.step_count = 0
        self.frame_count = 0
        self._window_start = 0.0
        self._window_steps = 0
        self._window_sim = 0.0
        self._window_frames = 0
        self._fps = 0.0
        self._realtime = 0.0

        mujoco.mj_forward(model, data)
        self.scene = scene if scene is not None else MujocoScene(server, model, scene_config)
        if self.config.set_camera:
            self._aim_camera()
        self._build_gui()

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> Viewer:
        """Start the simulation thread (once)."""
        if self._started:
            raise RuntimeError("viewer already started")
        self._started = True
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the simulation thread, fail pending commands, stop the server if owned."""
        self._stop.set()
        self._commands.put((lambda: None, Future()))  # wake the loop if it waits
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        self._fail_pending()
        if self._owns_server:
            self._owns_server = False
            try:
                self.server.stop()
            except RuntimeError:
                pass  # event loop already closed

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    @property
    def sim_thread(self) -> threading.Thread:
        return self._thread

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def speed(self) -> float:
        return self._speed

    def wait(self) -> None:
        """Block until :meth:`stop` (or Ctrl+C, which stops the viewer)."""
        try:
            while not self._stop.wait(0.25):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- commands --------------------------------------------------------------------------
    def submit(self, fn: Callable[[], T]) -> Future[T]:
        """Run ``fn()`` on the simulation thread between steps; the future gets its result.

        This is the only safe way to read or change ``model``/``data`` from another thread.
        The frame is re-pushed after every command.
        """
        if self._stop.is_set():
            raise RuntimeError("viewer is stopped")
        future: Future[T] = Future()
        self._commands.put((fn, future))
        return future

    def call(self, fn: Callable[[], T], timeout: float | None = 5.0) -> T:
        """:meth:`submit` and wait for the result."""
        return self.submit(fn).result(timeout)

    def set_paused(self, paused: bool) -> Future[None]:
        return self.submit(lambda: self._set_paused(paused))

    def set_speed(self, speed: float) -> Future[None]:
        return self.submit(lambda: self._set_speed(speed))

    def reset(self) -> Future[None]:
        return self.submit(self._reset)

    def refresh_shapes(self, mesh_scale: np.ndarray | None = None) -> Future[None]:
        """After ``model.geom_size`` (etc.) changed: recompute kinematics and rescale nodes."""

        def run() -> None:
            mujoco.mj_forward(self.model, self.data)
            self.scene.refresh_shapes(self.model, mesh_scale)

        return self.submit(run)

    # -- simulation thread -----------------------------------------------------------------
    def _run(self) -> None:
        frame_dt = 1.0 / self.config.frame_rate
        status_dt = 1.0 / self.config.status_rate
        now = time.perf_counter()
        last = next_frame = next_status = self._window_start = now
        while not self._stop.is_set():
            # Sleep until the next frame is due, but wake at once for a command.
            self._drain_commands(max(0.0, next_frame - time.perf_counter()))
            if self._stop.is_set():
                break
            now = time.perf_counter()
            dt = min(now - last, _MAX_TICK_S)
            last = now
            if not self._paused:
                self._advance(dt, deadline=now + frame_dt)
            now = time.perf_counter()
            if now >= next_frame:
                if self._dirty:
                    self._push_frame()
                # Never schedule catch-up bursts after a stall.
                next_frame = max(next_frame + frame_dt, now)
            if now >= next_status:
                self._update_status(now)
                next_status = now + status_dt

    def _drain_commands(self, timeout: float) -> None:
        try:
            item = self._commands.get(timeout=timeout) if timeout > 0 else \
                self._commands.get_nowait()
        except queue.Empty:
            return
        while True:
            fn, future = item
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn())
                except BaseException as e:  # handed to the caller, never kills the loop
                    future.set_exception(e)
            self._dirty = True
            try:
                item = self._commands.get_nowait()
            except queue.Empty:
                return

    def _fail_pending(self) -> None:
        while True:
            try:
                _, future = self._commands.get_nowait()
            except queue.Empty:
                return
            if future.set_running_or_notify_cancel():
                future.set_exception(RuntimeError("viewer stopped before the command ran"))

    def _advance(self, dt: float, deadline: float) -> None:
        """Step until the sim-time budget is spent or the frame deadline passes."""
        self._budget += dt * self._speed
        self._capped = False
        while self._budget > 0.0:
            t0 = self.data.time
            try:
                self._step_fn(self.model, self.data)
            except Exception:  # a broken step_fn pauses the viewer instead of killing the loop
                self._error = traceback.format_exc(limit=3)
                print(f"herd viewer: step_fn failed, pausing\n{self._error}")
                self._set_paused(True)
                return
            # A reset inside step_fn moves time backwards; count one timestep then.
            advanced = self.data.time - t0
            if not advanced > 0.0:
                advanced = self.model.opt.timestep
            self._budget -= advanced
            self.step_count += 1
            self._window_steps += 1
            self._window_sim += advanced
            self._dirty = True
            if time.perf_counter() > deadline:
                # Cannot keep up: drop the backlog rather than spiral.
                self._capped = self._budget > 0.0
                self._budget = min(self._budget, 0.0)
                return

    def _push_frame(self) -> None:
        self.scene.update(self.data)
        self.server.flush()  # send the frame now instead of at the next 1/60 s window
        self._dirty = False
        self.frame_count += 1
        self._window_frames += 1

    def _set_paused(self, paused: bool) -> None:
        self._paused = paused
        self._budget = 0.0
        if not paused:
            self._error = None
        self.pause_button.label = "Play" if paused else "Pause"
        self.pause_button.icon = viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE
        self._update_status(time.perf_counter())

    def _set_speed(self, speed: float) -> None:
        lo, hi = self.config.min_speed, self.config.max_speed
        self._speed = float(min(max(speed, lo), hi)) if math.isfinite(speed) else 1.0
        self._budget = 0.0

    def _reset(self) -> None:
        self._reset_fn(self.model, self.data)
        self._budget = 0.0
        self.step_count = 0

    def _update_status(self, now: float) -> None:
        span = now - self._window_start
        if span > 0.0:
            self._fps = self._window_frames / span
            self._realtime = self._window_sim / span
        self._window_start = now
        self._window_steps = self._window_frames = 0
        self._window_sim = 0.0
        state = "Paused" if self._paused else "Running"
        if self._capped:
            state += " (capped: the step is slower than real time)"
        lines = [
            f"**{state}**, t = {self.data.time:.2f} s, {self.step_count} steps",
            f"speed {self._speed:.2f}x, actual {self._realtime:.2f}x, {self._fps:.0f} fps",
        ]
        if self._error:
            lines.append(f"step_fn error: `{self._error.strip().splitlines()[-1]}`")
        self.status.content = "  \n".join(lines)

    # -- construction ------------------------------------------------------------------------
    def _aim_camera(self) -> None:
        center = np.asarray(self.model.stat.center, dtype=np.float64)
        extent = float(self.model.stat.extent) or 1.0
        direction = np.array([1.0, -1.0, 0.8]) / np.linalg.norm([1.0, -1.0, 0.8])
        self.server.initial_camera.position = tuple(center + 1.5 * extent * direction)
        self.server.initial_camera.look_at = tuple(center)

    def _build_gui(self) -> None:
        gui = self.server.gui
        # Callbacks only enqueue: they run concurrently in viser's thread pool.
        with gui.add_folder(self.config.title):
            self.status = gui.add_markdown("starting...")
            paused = self.config.start_paused
            self.pause_button = gui.add_button(
                "Play" if paused else "Pause",
                icon=viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE,
            )
            self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.speed_slider = gui.add_slider(
                "Speed", min=self.config.min_speed, max=self.config.max_speed, step=0.05,
                initial_value=self.config.speed,
            )

        @self.pause_button.on_click
        def _(_: Any) -> None:
            self._enqueue_from_gui(lambda: self._set_paused(not self._paused))

        @self.reset_button.on_click
        def _(_: Any) -> None:
            self._enqueue_from_gui(self._reset)

        @self.speed_slider.on_update
        def _(_: Any) -> None:
            value = float(self.speed_slider.value)  # read now: the slider may move again
            self._enqueue_from_gui(lambda: self._set_speed(value))

    def _enqueue_from_gui(self, fn: Callable[[], Any]) -> None:
        if not self._stop.is_set():
            self._commands.put((fn, Future()))


def serve(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    step_fn: StepFn | None = None,
    reset_fn: ResetFn | None = None,
    config: ViewerConfig | None = None,
    scene_config: SceneConfig | None = None,
) -> Viewer:
    """Start a viser server and a running :class:`Viewer` on it; print the URL.

    ``port=0`` lets the OS choose (read it back with ``viewer.server.get_port()``); a busy
    port makes viser try the next ones. :meth:`Viewer.stop` also stops this server.
    """
    server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        viewer = Viewer(model, data, server, step_fn=step_fn, reset_fn=reset_fn, config=config,
                        scene_config=scene_config, owns_server=True)
    except BaseException:
        server.stop()
        raise
    viewer.start()
    print(f"herd viewer: http://{host}:{server.get_port()}")
    return viewer
