"""Batched rollouts of one policy on many robots F(α): one α per episode, exact accounting.

``Sampler(task, robot, workers, seed)`` keeps ``workers`` persistent processes alive for its
lifetime, each owning ``envs_per_worker`` environments and receiving a numpy copy of the policy
with every request. :meth:`Sampler.sample` deals N episodes out to the workers; a worker runs
each of its episodes whole in one compiled call (:meth:`HerdEnv.rollout`, policy, controller,
physics, reward and observation in :mod:`herd_core.step_kernel`) and sends back the finished
paths. A task whose reward is computed in Python (YCB) runs ``envs_per_worker`` episodes in
lockstep instead, the policy evaluated once per env step for all of them. Independent worker
processes beat one process stepping a 2-thread ``mujoco.batch`` and beat lockstep IPC
(shared/reference/performance.md §2, §6).
``workers=0`` runs the same code in the calling process: the reference for tests.

Determinism. Episode i depends only on (its α, ``seeds[i]``, its noise seed, the policy):

* the scene is reset with ``env.reset(seed=seeds[i])`` after ``env.set_alpha(alphas[i])``;
* stochastic actions draw from ``np.random.default_rng(noise_seeds[i])``, by default
  ``default_rng([sampler.seed, seeds[i]])``: a stream of its own, not the scene's (gymnasium
  seeds the scene with the same integer, and two streams from one seed would be correlated);
* the policy mean is computed row by row (the compiled ``herd_core.policy.mean_row``, which
  ``GaussianMLPPolicy.mean_rowwise`` and ``act`` also run): a BLAS matrix product may round a
  row differently depending on the batch size and the row's position, and those differ with
  the number of workers;
* episode i's normal draws are ``default_rng(noise_seeds[i]).standard_normal((horizon,
  act_dim))``, row t for step t: the same numbers as one ``standard_normal(act_dim)`` per step.

So the same call returns bit-identical paths for any ``workers`` and ``envs_per_worker``
(``tests/test_sampler.py``). Pass ``noise_seeds = [[s, i] for i in range(n)]`` with
``seeds = s + arange(n)`` to draw exactly the episodes of :func:`herd_core.evaluation.evaluate`.

Errors inside a worker come back as :class:`SamplerError` carrying the worker's traceback;
a worker that dies is reported the same way and the sampler refuses further use. Workers
ignore SIGINT (the parent shuts them down) and exit on their own when the parent's end of the
pipe closes, so a killed parent (kill -9) leaves no process behind.

No torch here: the workers import numpy, numba, mujoco and the environment only.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
import traceback
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection

import numpy as np

from herd_core.control import DEFAULT_IK_MAX_STEP, check_ik_max_step
from herd_core.policy import GaussianMLPPolicy
from herd_core.tasks import HORIZON, episode_success
from herd_core.tasks.base import TaskKind, sparse_reward

REWARDS = ("sparse", "dense")
BACKENDS = ("process", "ray")
# spawn: a fresh interpreter per worker, no copy of the parent's torch/MuJoCo state (fork
# would duplicate torch's thread pools and any open MuJoCo renderer).
_MP_CONTEXT = "spawn"
_READY_TIMEOUT_S = 300.0


class SamplerError(RuntimeError):
    """A worker failed; the message holds the worker's own traceback."""


@dataclass
class Trajectory:
    """One episode on one robot. Arrays are per env step t = 0..T-1."""

    obs: np.ndarray            # (T, obs_dim): the observation the action was chosen on
    act: np.ndarray            # (T, act_dim): the action as sampled (the env clips it)
    rewards: np.ndarray        # (T,): the requested reward ("sparse" or "dense")
    sparse_rewards: np.ndarray  # (T,)
    dense_rewards: np.ndarray   # (T,)
    success: np.ndarray        # (T,) bool: the task's per-step success flag
    last_obs: np.ndarray       # (obs_dim,): the observation after the last action, for V(s_T)
    terminated: bool           # a true terminal state (never for the HMS tasks: time limit only)
    alpha: np.ndarray          # (D,)
    seed: int

    @property
    def length(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def success_steps(self) -> int:
        return int(np.sum(self.success))

    @property
    def succeeded(self) -> bool:
        return bool(episode_success(self.success))

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))


@dataclass
class Batch:
    """The paths of one :meth:`Sampler.sample` call, in request order, and what they cost."""

    paths: list[Trajectory]
    episodes: int          # simulated episodes (= len(paths))
    env_steps: int         # simulated env steps (each = FRAME_SKIP physics steps)
    wall_time: float = 0.0  # seconds spent in sample(), for throughput reports only
    extra: dict = field(default_factory=dict)

    @property
    def successes(self) -> np.ndarray:
        return np.array([p.succeeded for p in self.paths], dtype=bool)

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean()) if self.paths else 0.0

    @property
    def returns(self) -> np.ndarray:
        return np.array([p.episode_return for p in self.paths])

    @property
    def obs(self) -> np.ndarray:
        return np.concatenate([p.obs for p in self.paths])

    @property
    def act(self) -> np.ndarray:
        return np.concatenate([p.act for p in self.paths])

    @property
    def steps(self) -> np.ndarray:
        """Step index t of every row of :attr:`obs` (the baseline's time feature)."""
        return np.concatenate([np.arange(p.length) for p in self.paths])


@dataclass(frozen=True)
class _Request:
    """One worker's share of a sample() call (plain arrays: cheap to pickle)."""

    policy: GaussianMLPPolicy
    alphas: np.ndarray
    seeds: np.ndarray
    noise_seeds: np.ndarray
    deterministic: bool
    reward: str
    horizon: int
    starts: tuple | None = None   # per episode: a start-state dict (HerdEnv.reset) or None


def _start_episode(env, req: _Request, i: int) -> np.ndarray:
    """Put ``env`` at the start of episode i; returns its first observation."""
    # Reset, switch robot, reset again: set_alpha's mj_setConst reads whatever scene (door
    # position, ...) the model holds, so writing episode i's scene first makes its derived
    # constants, hence the whole episode, independent of what this env ran before (otherwise
    # ~1e-16 differences, which chaotic contacts amplify).
    seed = int(req.seeds[i])
    env.reset(seed=seed)
    env.set_alpha(req.alphas[i])
    start = req.starts[i] if req.starts is not None else None
    obs, _ = env.reset(seed=seed, options={"start": start} if start is not None else None)
    return obs


def _trajectory(req: _Request, i: int, obs, act, success, dense, last_obs,
                terminated: bool) -> Trajectory:
    success = np.asarray(success, dtype=bool)
    sparse = np.where(success, sparse_reward(True), sparse_reward(False))
    dense = np.asarray(dense, dtype=np.float64)
    return Trajectory(
        obs=np.asarray(obs, dtype=np.float64).reshape(-1, req.policy.obs_dim),
        act=np.asarray(act, dtype=np.float64).reshape(-1, req.policy.act_dim),
        rewards=sparse if req.reward == "sparse" else dense, sparse_rewards=sparse,
        dense_rewards=dense, success=success, last_obs=np.asarray(last_obs, dtype=np.float64),
        terminated=terminated, alpha=np.array(req.alphas[i], dtype=np.float64),
        seed=int(req.seeds[i]))


def _noise(req: _Request, i: int, steps: int, act_dim: int) -> np.ndarray | None:
    """Episode i's normal draws, one row per step (the same stream as one draw per step)."""
    if req.deterministic:
        return None
    return np.random.default_rng(list(req.noise_seeds[i])).standard_normal((steps, act_dim))


def _run_episodes(envs: Sequence, req: _Request) -> list[Trajectory]:
    """Run the request's episodes: whole in one compiled call each (:meth:`HerdEnv.rollout`),
    or, for a task whose reward is computed in Python, ``len(envs)`` at a time in lockstep
    with the policy evaluated once per env step for all of them."""
    if envs[0].task.kind != TaskKind.PYTHON:
        env, out = envs[0], []
        for i in range(req.alphas.shape[0]):
            _start_episode(env, req, i)
            r = env.rollout(req.policy, _noise(req, i, req.horizon, req.policy.act_dim),
                            req.horizon)
            out.append(_trajectory(req, i, r["obs"], r["act"], r["success"], r["dense"],
                                   r["last_obs"], terminated=False))
        return out
    return _run_lockstep(envs, req)


def _run_lockstep(envs: Sequence, req: _Request) -> list[Trajectory]:
    policy = req.policy
    std = np.exp(policy.log_std)
    n = req.alphas.shape[0]
    out: list[Trajectory] = []
    for first in range(0, n, len(envs)):
        idx = list(range(first, min(first + len(envs), n)))
        group = envs[:len(idx)]
        obs = [_start_episode(env, req, i) for env, i in zip(group, idx, strict=True)]
        noise = [_noise(req, i, req.horizon, policy.act_dim) for i in idx]
        rec: list[dict[str, list]] = [
            {"obs": [], "act": [], "dense": [], "succ": []} for _ in idx]
        done = [False] * len(idx)
        terminated = [False] * len(idx)
        for t in range(req.horizon):
            active = [j for j in range(len(idx)) if not done[j]]
            if not active:
                break
            mean = policy.mean_rowwise(np.stack([obs[j] for j in active]))
            for row, j in enumerate(active):
                a = mean[row]
                z = noise[j]
                if z is not None:
                    a = a + std * z[t]   # GaussianMLPPolicy.act: mean + std * N(0, 1)
                o2, _, term, trunc, info = group[j].step(a)
                r = rec[j]
                r["obs"].append(obs[j])
                r["act"].append(a)
                r["dense"].append(info["dense_reward"])
                r["succ"].append(info["success"])
                obs[j] = o2
                if term or trunc:
                    done[j], terminated[j] = True, bool(term)
        for j, i in enumerate(idx):
            r = rec[j]
            out.append(_trajectory(req, i, r["obs"], r["act"], r["succ"], r["dense"], obs[j],
                                   terminated[j]))
    return out


def _make_envs(task: str, robot: str, count: int, seed: int, ik_max_step: float) -> list:
    from herd_core.env import make_env  # here, so importing this module stays cheap
    from herd_core.tasks import make_task

    if make_task(task).kind != TaskKind.PYTHON:
        count = 1   # its episodes run whole, one at a time (_run_episodes)
    return [make_env(task, robot, seed=seed + k, ik_max_step=ik_max_step) for k in range(count)]


def _env_info(env) -> dict:
    return {"obs_dim": int(env.observation_space.shape[0]),
            "act_dim": int(env.action_space.shape[0]), "alpha_dim": int(env.space.dim)}


def _worker_main(conn: Connection, task: str, robot: str, count: int, seed: int,
                 ik_max_step: float) -> None:
    """A worker's life: build envs, then serve requests until "close" or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    from herd_core.mujoco_warnings import route_mujoco_warnings

    route_mujoco_warnings()  # this process is the sampler's own
    try:
        envs = _make_envs(task, robot, count, seed, ik_max_step)
        conn.send(("ready", _env_info(envs[0])))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # parent gone: nobody left to serve
            return
        if msg[0] == "close":
            return
        try:
            result = ("ok", _run_episodes(envs, msg[1]))
        except Exception:
            result = ("error", traceback.format_exc())
        try:
            conn.send(result)
        except (BrokenPipeError, OSError):
            return


def _shutdown(procs: list, conns: list[Connection]) -> None:
    """Ask every worker to leave, then make sure it has (join, terminate, kill)."""
    for c in conns:
        try:
            c.send(("close",))
        except (BrokenPipeError, OSError, EOFError):
            pass
    deadline = time.monotonic() + 5.0
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.terminate()
            p.join(2.0)
        if p.is_alive():
            p.kill()
            p.join()
    for c in conns:
        c.close()
    procs.clear()
    conns.clear()


def _deal(n: int, parts: int) -> list[np.ndarray]:
    """Episode indices of each part, dealt round-robin (part k gets k, k + parts, ...).

    Not contiguous chunks: a batch is often ordered by kind (a curriculum stage's own episodes
    first, then its replays; the Jacobian's 72 perturbed robots then the unperturbed one), and
    kinds differ in cost (an object held for all 200 steps keeps ~6 contacts), so contiguous
    chunks left one worker idle for a third of a mustard batch. Each episode's trajectory
    depends only on its own seed, robot and start, so the deal changes no result.
    """
    return [np.arange(k, n, parts) for k in range(parts)]


class Sampler:
    """Persistent rollout workers for one (task, robot); use as a context manager.

    ``workers=0``: in-process (reference and tests). ``backend="ray"``: the workers are Ray
    actors instead of processes (same results; needs ``pip install ray``). ``seed`` enters
    only the default noise seeds ``[seed, seeds[i]]``.
    """

    def __init__(self, task: str, robot: str, workers: int = 2, seed: int = 0, *,
                 envs_per_worker: int = 4, backend: str = "process",
                 ik_max_step: float = DEFAULT_IK_MAX_STEP) -> None:
        if workers < 0 or envs_per_worker < 1:
            raise ValueError(f"need workers >= 0 and envs_per_worker >= 1, got {workers}, "
                             f"{envs_per_worker}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
        self.task, self.robot = task, robot
        self.ik_max_step = check_ik_max_step(ik_max_step)
        self.workers, self.seed = int(workers), int(seed)
        self.envs_per_worker = int(envs_per_worker)
        self.backend = backend if workers > 0 else "local"
        self.episodes = 0   # lifetime totals, for the caller's sanity checks
        self.env_steps = 0
        self._procs: list = []
        self._conns: list[Connection] = []
        self._actors: list = []
        self._envs: list = []
        self._broken: str | None = None
        self._ray_owned = False
        self._closed = False
        if self.workers == 0:
            self._envs = _make_envs(task, robot, self.envs_per_worker, self.seed,
                                    self.ik_max_step)
            self.info = _env_info(self._envs[0])
        elif backend == "ray":
            self._start_ray()
        else:
            self._start_processes()
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)

    # -- lifecycle ----------------------------------------------------------------------------
    def _start_processes(self) -> None:
        ctx = mp.get_context(_MP_CONTEXT)
        for k in range(self.workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker_main, name=f"herd-sampler-{k}", daemon=True,
                            args=(child, self.task, self.robot, self.envs_per_worker,
                                  self.seed + 1000 * (k + 1), self.ik_max_step))
            p.start()
            child.close()  # so that the parent sees EOF if the worker dies
            self._procs.append(p)
            self._conns.append(parent)
        infos = []
        try:
            for k in range(self.workers):
                infos.append(self._receive(k, timeout=_READY_TIMEOUT_S, what="start"))
        except BaseException:
            _shutdown(self._procs, self._conns)
            raise
        self.info = infos[0]

    def _start_ray(self) -> None:
        try:
            import ray  # pyright: ignore[reportMissingImports]  (the optional "ray" extra)
        except ImportError as e:
            raise ImportError("backend='ray' needs Ray: pip install ray") from e
        if not ray.is_initialized():
            # ours to stop at close(); a cluster the caller connected to is left alone
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
            self._ray_owned = True
        actor_cls = ray.remote(num_cpus=1)(_RayWorker)
        self._actors = [actor_cls.remote(self.task, self.robot, self.envs_per_worker,
                                         self.seed + 1000 * (k + 1), self.ik_max_step)
                        for k in range(self.workers)]
        self.info = ray.get([a.info.remote() for a in self._actors])[0]

    def close(self) -> None:
        """Stop the workers (idempotent). Called by ``with`` and at garbage collection."""
        if self._closed:
            return
        self._closed = True
        self._finalizer()
        if self._actors:
            import ray  # pyright: ignore[reportMissingImports]  (the optional "ray" extra)

            for a in self._actors:
                ray.kill(a)
            self._actors.clear()
            if self._ray_owned:
                ray.shutdown()
        for env in self._envs:
            env.close()
        self._envs.clear()

    def __enter__(self) -> Sampler:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def obs_dim(self) -> int:
        return self.info["obs_dim"]

    @property
    def act_dim(self) -> int:
        return self.info["act_dim"]

    @property
    def alpha_dim(self) -> int:
        return self.info["alpha_dim"]

    # -- sampling -----------------------------------------------------------------------------
    def sample(self, policy: GaussianMLPPolicy, alphas: np.ndarray, seeds: np.ndarray,
               deterministic: bool = False, reward: str = "sparse", *,
               noise_seeds: np.ndarray | None = None, horizon: int = HORIZON,
               starts: Sequence[dict | None] | None = None) -> Batch:
        """N episodes, episode i on robot ``alphas[i]`` with reset seed ``seeds[i]``.

        ``starts[i]``, when given and not None, is a demonstration state episode i starts from
        (after the seeded scene reset; see ``HerdEnv.reset``'s ``start`` option).

        ``horizon`` < 200 stops episodes early (truncated, for tests); the env's own time
        limit is 200. Raises ValueError on bad inputs before anything is simulated.
        """
        if self._closed:
            raise RuntimeError("sampler is closed")
        if self._broken:
            raise SamplerError(f"sampler unusable after an earlier worker failure:\n{self._broken}")
        req = self._request(policy, alphas, seeds, deterministic, reward, noise_seeds, horizon,
                            starts)
        n = req.alphas.shape[0]
        t0 = time.perf_counter()
        if n == 0:
            paths: list[Trajectory] = []
        elif self.workers == 0:
            paths = _run_episodes(self._envs, req)
        else:
            dealt = [i for i in _deal(n, self.workers) if i.size]
            subs = [_Request(policy=req.policy, alphas=req.alphas[i], seeds=req.seeds[i],
                             noise_seeds=req.noise_seeds[i], deterministic=req.deterministic,
                             reward=req.reward, horizon=req.horizon,
                             starts=None if req.starts is None
                             else tuple(req.starts[j] for j in i))
                    for i in dealt]
            try:
                parts = self._run_ray(subs) if self._actors else self._run_processes(subs)
            except SamplerError:
                raise
            except BaseException as e:
                # e.g. Ctrl-C while workers still owe answers: the pipes are out of step now
                self._broken = f"interrupted by {type(e).__name__}"
                raise
            slots: list[Trajectory | None] = [None] * n
            for i, part in zip(dealt, parts, strict=True):
                for j, p in zip(i, part, strict=True):
                    slots[j] = p
            paths = [p for p in slots if p is not None]
            if len(paths) != n:
                raise SamplerError(f"the workers returned {len(paths)} of {n} episodes")
        steps = sum(p.length for p in paths)
        self.episodes += n
        self.env_steps += steps
        return Batch(paths=paths, episodes=n, env_steps=steps,
                     wall_time=time.perf_counter() - t0)

    def _request(self, policy, alphas, seeds, deterministic, reward, noise_seeds,
                 horizon, starts=None) -> _Request:
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; valid: {', '.join(REWARDS)}")
        if not isinstance(policy, GaussianMLPPolicy):
            raise TypeError(f"policy must be a GaussianMLPPolicy, got {type(policy).__name__}")
        if (policy.obs_dim, policy.act_dim) != (self.obs_dim, self.act_dim):
            raise ValueError(f"policy maps {policy.obs_dim} -> {policy.act_dim} but "
                             f"{self.task} needs {self.obs_dim} -> {self.act_dim}")
        a = np.array(alphas, dtype=np.float64, ndmin=2)
        if a.ndim != 2 or a.shape[1] != self.alpha_dim:
            raise ValueError(f"alphas must be (N, {self.alpha_dim}), got shape {a.shape}")
        if not np.isfinite(a).all() or (a < 0).any() or (a > 1).any():
            raise ValueError("alphas must be finite and inside [0, 1]^D")
        s = np.asarray(seeds)
        if s.shape != (a.shape[0],) or not np.issubdtype(s.dtype, np.integer) or (s < 0).any():
            raise ValueError(f"seeds must be ({a.shape[0]},) non-negative integers, "
                             f"got {s.dtype} {s.shape}")
        if noise_seeds is None:
            ns = np.stack([np.full(a.shape[0], self.seed, dtype=np.int64),
                           s.astype(np.int64)], axis=1)
        else:
            ns = np.array(noise_seeds, ndmin=2)
            if ns.shape[0] != a.shape[0] or not np.issubdtype(ns.dtype, np.integer) \
                    or (ns < 0).any():
                raise ValueError(f"noise_seeds must be ({a.shape[0]}, k) non-negative integers")
        if not 1 <= int(horizon) <= HORIZON:
            raise ValueError(f"horizon must be in 1..{HORIZON}, got {horizon}")
        if starts is not None:
            starts = tuple(starts)
            if len(starts) != a.shape[0]:
                raise ValueError(f"starts must have one entry (a state dict or None) per "
                                 f"episode: {len(starts)} for {a.shape[0]} episodes")
            if any(st is not None and not isinstance(st, dict) for st in starts):
                raise ValueError("each entry of starts must be a state dict or None")
        return _Request(policy=policy.copy(), alphas=a, seeds=s.astype(np.int64),
                        noise_seeds=ns.astype(np.int64), deterministic=bool(deterministic),
                        reward=reward, horizon=int(horizon), starts=starts)

    def _receive(self, k: int, timeout: float | None, what: str):
        conn, proc = self._conns[k], self._procs[k]
        try:
            if timeout is not None and not conn.poll(timeout):
                raise SamplerError(f"worker {k} gave no answer to {what} within {timeout:.0f} s")
            status, payload = conn.recv()
        except (EOFError, OSError) as e:
            proc.join(1.0)
            raise SamplerError(f"worker {k} (pid {proc.pid}) died during {what} "
                               f"(exit code {proc.exitcode})") from e
        if status == "error":
            raise SamplerError(f"worker {k} failed during {what}; its traceback:\n{payload}")
        return payload

    def _run_processes(self, subs: list[_Request]) -> list[list[Trajectory]]:
        for k, sub in enumerate(subs):
            self._conns[k].send(("sample", sub))
        results, first_error = [], None
        # Collect every answer even after a failure, so the pipes stay in step.
        for k in range(len(subs)):
            try:
                results.append(self._receive(k, timeout=None, what="sample"))
            except SamplerError as e:
                first_error = first_error or e
                if not self._procs[k].is_alive():
                    self._broken = str(e)
        if first_error is not None:
            raise first_error
        return results

    def _run_ray(self, subs: list[_Request]) -> list[list[Trajectory]]:
        import ray  # pyright: ignore[reportMissingImports]  (the optional "ray" extra)

        refs = [a.run.remote(sub) for a, sub in zip(self._actors, subs, strict=False)]
        try:
            return ray.get(refs)
        except ray.exceptions.RayTaskError as e:
            raise SamplerError(f"ray worker failed; its traceback:\n{e}") from e


class _RayWorker:
    """The Ray actor form of a worker process (same envs, same episode code)."""

    def __init__(self, task: str, robot: str, count: int, seed: int, ik_max_step: float) -> None:
        self.envs = _make_envs(task, robot, count, seed, ik_max_step)

    def info(self) -> dict:
        return _env_info(self.envs[0])

    def run(self, req: _Request) -> list[Trajectory]:
        return _run_episodes(self.envs, req)
