"""The natively batched Gymnasium env: ``B`` highway worlds stepped in one array call.

``gymnasium.make_vec("gtpslam_env/Highway-v0", num_envs=B, vectorization_mode="vector_entry_point")``;
``num_workers=W`` shards the ``B`` worlds over ``W`` processes (this one and ``W - 1`` workers, each
stepping its ``B/W`` worlds in one array call), for the cores of a machine.
"""

from __future__ import annotations

import multiprocessing
import time
import traceback
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, create_shared_memory, read_from_shared_memory

from gtpslam_env.action import action_space
from gtpslam_env.batch import WorldBatch
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.errors import ActionError, EpisodeOverError
from gtpslam_env.observation import observation_space
from gtpslam_env.opponents import batch_opponent


def _autoreset_mode(value: AutoresetMode | str) -> AutoresetMode:
    """An :class:`AutoresetMode`, or its value or name in any case (``"NextStep"``, ``"next_step"``, ``"disabled"``)."""
    if isinstance(value, AutoresetMode):
        return value
    if isinstance(value, str):
        key = value.replace("_", "").lower()
        for mode in AutoresetMode:
            if key in (mode.value.lower(), mode.name.replace("_", "").lower()):
                return mode
    options = ", ".join(repr(m.value) for m in AutoresetMode)
    raise ValueError(f"autoreset_mode = {value!r} is invalid: expected an AutoresetMode or one of {options}")


class HighwayVectorEnv(VectorEnv):
    """
    ## Description

    ``num_envs`` independent worlds of :class:`gtpslam_env.envs.HighwaySlamEnv` (the ego's view,
    ``gym.make("gtpslam_env/Highway-v0")``), stepped together: the simulation, the ego's sensing,
    the opponents, the reward, the observations, the episode ends and the resets of all worlds are
    array calls over a leading world axis (:class:`gtpslam_env.batch.WorldBatch`), with the single
    env's model functions. World ``i`` with seed ``s`` makes exactly the transitions of the single
    env with seed ``s`` (its observations, rewards and flags; a test checks it to 1e-9 over whole
    episodes): the same scenario, the same random draws, the same opponents.

    ## Spaces

    ``single_observation_space`` and ``single_action_space`` are the single env's (the ``Dict``, or
    the flat float32 ``Box`` with ``config["observation"] = "flat"``; ``Box(-max_yaw_rate,
    max_yaw_rate, (1,))``); ``observation_space`` and ``action_space`` batch them over the worlds.
    Actions: an array of shape ``(num_envs, 1)`` (or ``(num_envs,)``) of yaw rates [rad/s]; finite
    values beyond the bound are clipped (the ``Box`` convention), NaN or ±inf, a wrong shape or a
    non-numeric array raise :class:`~gtpslam_env.errors.ActionError` naming the world.

    ## Autoreset

    Gymnasium 1.x's :class:`~gymnasium.vector.AutoresetMode`, ``metadata["autoreset_mode"]``:

    - ``NEXT_STEP`` (the default, Gymnasium's default): the step after a world's episode ended
      resets that world (its action is ignored) and returns the new episode's first observation
      with reward 0 and both flags ``False``;
    - ``SAME_STEP``: the step that ends an episode resets the world at once and returns the new
      first observation; ``info["final_obs"]`` (an object array, one observation per world) and
      ``info["final_info"]`` hold the last observation and info of the ended episode (masks
      ``info["_final_obs"]``, ``info["_final_info"]``);
    - ``DISABLED``: no automatic reset; reset ended worlds with
      ``reset(options={"reset_mask": mask})`` (stepping one raises
      :class:`~gtpslam_env.errors.EpisodeOverError`).

    A world's next seed after an autoreset follows Gymnasium's ``reset()`` rule for the single env:
    a draw from a generator seeded by that world's last explicit seed.

    ## Infos

    The single env's keys, batched Gymnasium style (``info[key]`` an array over the worlds and
    ``info["_" + key]`` the mask of worlds that have it): ``"step"``, ``"collision"``,
    ``"off_road"`` (every world) and ``"stage_cost"`` (worlds that stepped). With
    ``record_episodes=True``, ``info["episode_log"]`` holds the
    :class:`~gtpslam_env.log.EpisodeLog` of each episode that ended at that step.

    ## Arguments

    ```python
    import gymnasium as gym, gtpslam_env
    envs = gym.make_vec("gtpslam_env/Highway-v0", num_envs=1024, vectorization_mode="vector_entry_point",
                        config={"observation": "flat"})
    ```

    - ``config``: as the single env's (validated the same way). Not available here, so a
      :class:`~gtpslam_env.config.ConfigError`: ``online_estimator`` and ``estimator`` (they stay
      single-env features) and opponents without a batched form (``"receding"``; see
      :func:`gtpslam_env.opponents.batch_opponent`).
    - ``autoreset_mode``: see Autoreset (an :class:`~gymnasium.vector.AutoresetMode` or its value).
    - ``record_episodes``: keep every world's episode log (off by default: it needs every
      vehicle's returns and a Python call per world and step).
    - ``max_episode_steps``: truncate an episode after this many steps (what ``gym.make``'s
      ``TimeLimit`` does for the single env; ``make_vec`` passes the registration's, the default horizon).
    - ``render_mode``: only ``None`` (draw with the single env).
    - ``num_workers``: shard the worlds over this many processes, this one and ``num_workers - 1``
      workers (default 1: every world in this process). See Sharding.
    - ``worker_context``: the :mod:`multiprocessing` start method of the workers (``None``: the
      platform's default; ``"fork"``, ``"spawn"``, ``"forkserver"``).

    ## Sharding

    With ``num_workers = W > 1`` the worlds are split into ``W`` contiguous shards (sizes differing
    by at most one; world ``i`` keeps its index): this process steps shard 0 and ``W - 1`` worker
    processes one shard each, every shard a ``HighwayVectorEnv`` stepped in one array call. A step
    sends the workers their actions, steps shard 0 meanwhile and gathers the replies (observations
    through Gymnasium's shared-memory buffers, the rest through pipes). Everything a world does
    depends only on its own seed and actions, so the transitions are exactly the unsharded env's (a
    test checks it to 1e-9 in every autoreset mode), seeds included (``reset(seed=s)`` still gives
    world ``i`` the seed ``s + i``). It pays off when the cores are free and the shards are large
    (hundreds of worlds): each step costs a pipe round trip per worker. The workers are started in
    the constructor (each solves its opponents' equilibrium once) and stopped by :meth:`close`;
    :attr:`world` is then ``None`` (the worlds live in the shards). An error raised in a worker is
    raised here with the worker's traceback in its message (as a :class:`WorkerError` if its type
    cannot be rebuilt from a message). :meth:`cpu_time` counts the workers' CPU time too.
    """

    def __init__(
        self,
        num_envs: int = 1,
        config: Mapping[str, Any] | None = None,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        record_episodes: bool = False,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        num_workers: int = 1,
        worker_context: str | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r} is invalid: expected an integer >= 1")
        if render_mode is not None:
            raise ValueError(
                f"render_mode = {render_mode!r} is invalid for the vector env: expected None "
                "(draw frames with the single env, gym.make(..., render_mode=...))"
            )
        integer = isinstance(max_episode_steps, (int, np.integer)) and not isinstance(max_episode_steps, bool)
        if max_episode_steps is not None and (not integer or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps = {max_episode_steps!r} is invalid: expected None or an integer >= 1")
        workers = isinstance(num_workers, (int, np.integer)) and not isinstance(num_workers, bool)
        if not workers or not 1 <= num_workers <= num_envs:
            raise ValueError(
                f"num_workers = {num_workers!r} is invalid: expected an integer in [1, num_envs = {num_envs}]"
            )
        cfg = validate_config(config)
        for key in ("online_estimator", "estimator"):
            if cfg[key] is not None:
                raise ConfigError(
                    f"config[{key!r}] = {cfg[key]!r} is not available in the vector env: estimators are a "
                    f"single-env feature; expected None (run the estimator on the single env, or on "
                    "episode logs: record_episodes=True)"
                )
        self.num_envs = int(num_envs)
        self.env_config = cfg
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.render_mode = None
        self.metadata = {"autoreset_mode": self.autoreset_mode, "render_modes": [], "render_fps": cfg["render_fps"]}
        self.num_workers = int(num_workers)
        self.record_episodes = bool(record_episodes)
        self.world: WorldBatch | None = None
        self._pool: _WorkerPool | None = None
        if self.num_workers == 1:
            opponents = batch_opponent(cfg["opponent"], cfg, self.num_envs, **cfg["opponent_options"])
            self.world = WorldBatch(cfg, self.num_envs, opponents, record_episodes=record_episodes)
            horizon_ = self.world.horizon
        else:
            from gtpslam_env.config import horizon as config_horizon

            horizon_ = config_horizon(cfg)
            options = {
                "autoreset_mode": self.autoreset_mode,
                "record_episodes": self.record_episodes,
                "max_episode_steps": max_episode_steps,
            }
            self._pool = _WorkerPool(self.num_envs, self.num_workers, cfg, options, worker_context)
        self._time_limit = horizon_ if max_episode_steps is None else int(max_episode_steps)
        self._max_yaw_rate = float(cfg["max_yaw_rate"])
        self.single_observation_space = observation_space(cfg)
        self.single_action_space = action_space(self._max_yaw_rate)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._started = np.zeros(self.num_envs, dtype=bool)  # sharded: which worlds have an episode
        self._ended = np.zeros(self.num_envs, dtype=bool)  # sharded: which worlds' episodes have ended

    # --- the Gymnasium API -------------------------------------------------------------------

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset every world (or those of ``options["reset_mask"]``, a ``(num_envs,)`` bool array).

        ``seed``: ``None`` (each world's next seed), an int ``s`` (world ``i`` gets ``s + i``) or
        one seed (or ``None``) per world.
        """
        b = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * b
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(b)]
        else:
            seeds = list(seed)
            if len(seeds) != b:
                raise ValueError(f"seed has {len(seeds)} entries: expected one per world ({b}), an int or None")
        mask = np.ones(b, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (b,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({b},) with at least one True, got {mask!r}"
                )
        worlds = np.flatnonzero(mask)
        if self._pool is not None:
            observations, infos = self._pool.reset(seeds, mask)
            self._autoreset[worlds] = False
            self._started[worlds] = True
            self._ended[worlds] = False
            return observations, infos
        self.world.reset(worlds, [seeds[i] for i in worlds.tolist()])
        self._autoreset[worlds] = False
        if mask.all():
            return self.world.ego_observation(), self._reset_infos(mask)
        return self.world.ego_observation(worlds), self._reset_infos(mask)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply one yaw rate per world and advance every world 5 Hz (see the class docstring)."""
        if self._pool is not None:
            return self._step_shards(actions)
        world = self.world
        if not world.started.all():
            raise EpisodeOverError("step before reset: call reset() to start every world's episode")
        mode = self.autoreset_mode
        reset_now = self._autoreset if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, dtype=bool)
        run = ~reset_now
        if mode == AutoresetMode.DISABLED and world.done.any():
            ended = np.flatnonzero(world.done).tolist()
            raise EpisodeOverError(
                f"worlds {ended} have ended their episodes and autoreset is disabled: reset them first "
                "(reset(options={'reset_mask': mask}))"
            )
        out = world.step(self._yaw_rates(actions, run), run)
        truncated = out["truncated"] | (world.k >= self._time_limit)
        truncated &= run
        terminated = out["terminated"] & run
        ended = terminated | truncated
        world.done |= ended
        rewards = np.where(run, out["reward"], 0.0)
        infos = self._step_infos(run, out["stage_cost"])
        if self.record_episodes and ended.any():
            logs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended).tolist():
                logs[i] = world.episode_log(i)
            infos["episode_log"], infos["_episode_log"] = logs, ended.copy()
        if reset_now.any():
            world.reset(np.flatnonzero(reset_now), [None] * int(reset_now.sum()))
            infos["collision"][reset_now] = world.collision[reset_now, 0]
            infos["off_road"][reset_now] = world.off_road[reset_now, 0]
        observations = world.ego_observation()
        if mode == AutoresetMode.SAME_STEP and ended.any():
            done = np.flatnonzero(ended)
            final_obs = np.full(self.num_envs, None, dtype=object)
            final_info: dict[str, Any] = {}
            for key in ("step", "collision", "off_road", "stage_cost"):
                final_info[key] = np.where(ended, infos[key], np.zeros_like(infos[key]))
                final_info["_" + key] = ended.copy()
            for i in done.tolist():
                final_obs[i] = self._row(observations, i)
            world.reset(done, [None] * done.size)
            fresh = world.ego_observation(done)
            if isinstance(observations, dict):
                for key, value in observations.items():
                    value[done] = fresh[key]
            else:
                observations[done] = fresh
            reset_infos = self._reset_infos(ended)
            for key in ("step", "collision", "off_road"):
                infos[key][done] = reset_infos[key][done]
            infos["_stage_cost"] = infos["_stage_cost"] & ~ended
            infos["stage_cost"] = np.where(ended, 0.0, infos["stage_cost"])
            infos["final_obs"], infos["_final_obs"] = final_obs, ended.copy()
            infos["final_info"], infos["_final_info"] = final_info, ended.copy()
        elif mode == AutoresetMode.NEXT_STEP:
            self._autoreset = ended
        return observations, rewards, terminated, truncated, infos

    def _step_shards(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """:meth:`step` of the sharded env: the checks here (with global world indices), the worlds in the workers."""
        if not self._started.all():
            raise EpisodeOverError("step before reset: call reset() to start every world's episode")
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._ended.any():
            ended = np.flatnonzero(self._ended).tolist()
            raise EpisodeOverError(
                f"worlds {ended} have ended their episodes and autoreset is disabled: reset them first "
                "(reset(options={'reset_mask': mask}))"
            )
        run = ~self._autoreset if mode == AutoresetMode.NEXT_STEP else np.ones(self.num_envs, dtype=bool)
        self._yaw_rates(actions, run)  # the checks, with this env's world indices
        observations, rewards, terminated, truncated, infos = self._pool.step(np.asarray(actions))
        ended = terminated | truncated
        if mode == AutoresetMode.NEXT_STEP:
            self._autoreset = ended
        elif mode == AutoresetMode.DISABLED:
            self._ended |= ended
        return observations, rewards, terminated, truncated, infos

    def cpu_time(self) -> float:
        """The CPU seconds used so far by this process (``time.process_time``) and, when sharded, by its workers."""
        return time.process_time() + (0.0 if self._pool is None else self._pool.cpu_time())

    def cpu_times(self) -> list[float]:
        """:meth:`cpu_time` per process: this one's first, then each worker's (shard order)."""
        return [time.process_time(), *([] if self._pool is None else self._pool.cpu_times())]

    @property
    def shard_sizes(self) -> list[int]:
        """The worlds each process steps (this one's first): ``[num_envs]`` unsharded."""
        return [self.num_envs] if self._pool is None else [len(shard) for shard in self._pool.shards]

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the workers (sharded); nothing to release otherwise (no viewer)."""
        if self._pool is not None:
            self._pool.close()

    def __del__(self) -> None:
        if getattr(self, "_pool", None) is not None and not getattr(self, "closed", True):
            self._pool.close()

    # --- helpers -------------------------------------------------------------------------------

    def episode_log(self, world: int) -> Any:
        """World ``world``'s :class:`~gtpslam_env.log.EpisodeLog` so far (needs ``record_episodes=True``);
        under ``NEXT_STEP`` that is the ended episode until the world's next step."""
        if self._pool is not None:
            return self._pool.episode_log(int(world))
        return self.world.episode_log(int(world))

    @property
    def seeds(self) -> np.ndarray:
        """Each world's current episode seed ``(num_envs,)``."""
        if self._pool is not None:
            return self._pool.seeds()
        return self.world.seeds.copy()

    def _row(self, observations: Any, i: int) -> Any:
        if isinstance(observations, dict):
            return {key: value[i].copy() for key, value in observations.items()}
        return observations[i].copy()

    def _yaw_rates(self, actions: Any, run: np.ndarray) -> np.ndarray:
        b, m = self.num_envs, self._max_yaw_rate
        arr = np.asarray(actions)
        if arr.dtype.kind not in "fiu":
            raise ActionError(
                f"actions = {actions!r} are not numeric: expected yaw rates [rad/s], an array of shape ({b}, 1) "
                f"in [{-m}, {m}]"
            )
        if arr.shape not in ((b, 1), (b,)):
            raise ActionError(
                f"actions have shape {arr.shape}: expected ({b}, 1) (or ({b},)), one yaw rate [rad/s] per world "
                f"in [{-m}, {m}]"
            )
        u = arr.reshape(b).astype(np.float64)
        bad = ~np.isfinite(u) & run
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ActionError(
                f"actions[{i}] = {float(u[i])!r} is not finite (world {i}): expected a yaw rate [rad/s] in [{-m}, {m}]"
            )
        return np.clip(np.where(run, u, 0.0), -m, m)

    def _reset_infos(self, mask: np.ndarray) -> dict[str, Any]:
        w = self.world
        return {
            "step": np.where(mask, w.k, 0),
            "_step": mask.copy(),
            "collision": w.collision[:, 0] & mask,
            "_collision": mask.copy(),
            "off_road": w.off_road[:, 0] & mask,
            "_off_road": mask.copy(),
        }

    def _step_infos(self, run: np.ndarray, stage_cost: np.ndarray) -> dict[str, Any]:
        w = self.world
        every = np.ones(self.num_envs, dtype=bool)
        step = w.k.copy()
        step[~run] = 0
        return {
            "step": step,
            "_step": every,
            "collision": w.collision[:, 0] & run,
            "_collision": every.copy(),
            "off_road": w.off_road[:, 0] & run,
            "_off_road": every.copy(),
            "stage_cost": np.where(run, stage_cost, 0.0),
            "_stage_cost": run.copy(),
        }


# --- sharding over worker processes -----------------------------------------------------------


class WorkerError(RuntimeError):
    """An error raised in a worker of a sharded :class:`HighwayVectorEnv` whose type cannot be rebuilt here."""


def _write_rows(views: Any, observations: Any, rows: slice) -> None:
    """Copy a shard's observations (a dict of arrays or one array) into its rows of the shared buffers."""
    if isinstance(views, Mapping):
        for key, value in observations.items():
            views[key][rows] = value
    else:
        views[rows] = observations


def _handle(env: HighwayVectorEnv, views: Any, rows: slice, command: str, arg: Any) -> Any:
    """One command to a shard's env (in a worker, or the shard this process steps itself)."""
    if command == "step":
        observations, *rest = env.step(arg)
        _write_rows(views, observations, rows)  # the observations go through the shared buffers
        return (None, *rest)
    if command == "reset":
        return env.reset(seed=arg[0], options=arg[1])
    if command == "episode_log":
        return env.episode_log(arg)
    if command == "seeds":
        return env.seeds
    if command == "cpu_time":
        return time.process_time()
    raise ValueError(f"unknown command {command!r}")


def _shard_worker(
    conn: Any, shard: range, total: int, config: dict[str, Any], options: dict[str, Any], memory: Any
) -> None:
    """A worker's loop: one unsharded :class:`HighwayVectorEnv` of its shard, driven by commands on ``conn``.
    A step's observations go to the shard's rows of the shared buffers ``memory``; the rest through the pipe."""
    try:
        env = HighwayVectorEnv(len(shard), config, **options)
        if env.env_config["opponent"] == "feedback":  # their re-linearised windows: compile or load the kernels now
            from gtpslam_env.solver.lq import compile_kernels

            compile_kernels()
        views = read_from_shared_memory(env.single_observation_space, memory, total)
        rows = slice(shard.start, shard.stop)
        conn.send(("ok", None))
    except BaseException as exc:  # noqa: BLE001  (reported to the parent, which raises it)
        conn.send(("error", (type(exc), str(exc), traceback.format_exc())))
        conn.close()
        return
    while True:
        try:
            command, arg = conn.recv()
        except (EOFError, OSError):  # the parent has gone
            break
        if command == "close":
            conn.send(("ok", None))
            break
        try:
            conn.send(("ok", _handle(env, views, rows, command, arg)))
        except BaseException as exc:  # noqa: BLE001
            conn.send(("error", (type(exc), str(exc), traceback.format_exc())))
    conn.close()


class _LocalShard:
    """Shard 0, stepped in this process, behind a pipe's ``send``/``recv``: ``send`` keeps the command and
    ``recv`` runs it, so that the workers (sent to first) step their shards meanwhile."""

    def __init__(self, shard: range, config: dict[str, Any], options: dict[str, Any], views: Any) -> None:
        self.env = HighwayVectorEnv(len(shard), config, **options)
        self._views, self._rows = views, slice(shard.start, shard.stop)
        self._command: tuple[str, Any] | None = None

    def send(self, message: tuple[str, Any]) -> None:
        self._command = message

    def recv(self) -> tuple[str, Any]:
        command, arg = self._command
        self._command = None
        if command == "cpu_time":  # this process's CPU time is counted by the caller already
            return ("ok", 0.0)
        try:
            return ("ok", _handle(self.env, self._views, self._rows, command, arg))
        except Exception as exc:  # noqa: BLE001  (raised by the caller once the workers have replied)
            return ("local error", exc)


def _rebuild_error(shard: int, worlds: range, error: tuple[type, str, str]) -> BaseException:
    """The worker's exception as the same type where it can be rebuilt from its message, else a :class:`WorkerError`."""
    kind, message, trace = error
    text = f"{message} (in worker {shard}, worlds {worlds.start}-{worlds.stop - 1}; its traceback:\n{trace})"
    try:
        exc = kind(text)
    except Exception:  # noqa: BLE001  (an exception type with another constructor)
        return WorkerError(f"{kind.__name__}: {text}")
    return exc if isinstance(exc, BaseException) else WorkerError(f"{kind.__name__}: {text}")


def _fill(template: Any, size: int) -> Any:
    """A shard's entry that its worker did not report: zeros, ``False`` or ``None`` of the template's kind."""
    if isinstance(template, dict):
        return {key: _fill(value, size) for key, value in template.items()}
    template = np.asarray(template)
    if template.dtype == object:
        return np.full((size, *template.shape[1:]), None, dtype=object)
    return np.zeros((size, *template.shape[1:]), dtype=template.dtype)


def _concatenate(parts: list[Any], sizes: list[int]) -> Any:
    """Concatenate the shards' batched values (arrays, or dicts of them, ``None`` where a shard has none)."""
    template = next(p for p in parts if p is not None)
    if isinstance(template, dict):
        keys = list(dict.fromkeys(key for p in parts if p is not None for key in p))
        out = {}
        for key in keys:
            values = [None if p is None else p.get(key) for p in parts]
            out[key] = _concatenate(values, sizes)
        return out
    filled = [_fill(template, size) if p is None else p for p, size in zip(parts, sizes, strict=True)]
    return np.concatenate(filled)


class _WorkerPool:
    """The shards of a sharded :class:`HighwayVectorEnv`: shard ``j`` holds worlds ``shards[j]``; shard 0 is
    stepped in this process, the others in one worker process each."""

    def __init__(
        self, num_envs: int, num_workers: int, config: dict[str, Any], options: dict[str, Any], context: str | None
    ) -> None:
        edges = np.linspace(0, num_envs, num_workers + 1).round().astype(int).tolist()
        self.shards = [range(lo, hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
        ctx = multiprocessing.get_context(context)
        # the steps' observations travel through shared buffers (one row per world), not pickled through the pipes
        self._space = observation_space(config)
        self._memory = create_shared_memory(self._space, num_envs, ctx)
        self._views = read_from_shared_memory(self._space, self._memory, num_envs)
        self._keys: list[str] | None = None  # the observation dict's key order, as the worlds give it
        self._num_envs = num_envs
        self._conns: list[Any] = []
        self._processes: list[Any] = []
        self._closed = False
        try:
            for shard in self.shards[1:]:  # the workers first: they build their envs while this one builds shard 0's
                parent, child = ctx.Pipe()
                process = ctx.Process(
                    target=_shard_worker,
                    args=(child, shard, num_envs, dict(config), options, self._memory),
                    daemon=True,
                )
                process.start()
                child.close()
                self._conns.append(parent)
                self._processes.append(process)
            self._conns.insert(0, _LocalShard(self.shards[0], config, options, self._views))
            self._gather(range(1, len(self.shards)))  # every worker built its env
        except BaseException:
            self.close()
            raise

    def _gather(self, shards: Sequence[int] | None = None) -> list[Any]:
        """Every asked shard's reply (in shard order: shard 0, this process's, runs first, while the workers
        run theirs); the first error, once all have replied."""
        shards = range(len(self.shards)) if shards is None else shards
        replies, error = [], None
        for j in shards:
            try:
                status, value = self._conns[j].recv()
            except (EOFError, OSError) as exc:
                status, value = "error", (WorkerError, f"worker {j} died ({exc!r})", "")
            if status == "local error" and error is None:
                error = value  # shard 0, stepped here: its own exception
            elif status == "error" and error is None:
                error = _rebuild_error(j, self.shards[j], value)
            replies.append(value)
        if error is not None:
            raise error
        return replies

    def reset(self, seeds: list[int | None], mask: np.ndarray) -> tuple[Any, dict[str, Any]]:
        asked = [j for j, shard in enumerate(self.shards) if mask[shard.start : shard.stop].any()]
        for j in asked:
            shard = self.shards[j]
            part = mask[shard.start : shard.stop]
            options = None if part.all() else {"reset_mask": part.copy()}
            self._conns[j].send(("reset", (seeds[shard.start : shard.stop], options)))
        replies = dict(zip(asked, self._gather(asked), strict=True))
        reset_sizes = [int(mask[self.shards[j].start : self.shards[j].stop].sum()) for j in asked]
        observations = _concatenate([replies[j][0] for j in asked], reset_sizes)
        if isinstance(observations, dict):
            self._keys = list(observations)
        sizes = [len(shard) for shard in self.shards]
        infos = _concatenate([replies[j][1] if j in replies else None for j in range(len(self.shards))], sizes)
        return observations, infos

    def step(self, actions: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        for conn, shard in zip(self._conns, self.shards, strict=True):
            conn.send(("step", actions[shard.start : shard.stop]))
        replies = self._gather()
        sizes = [len(shard) for shard in self.shards]
        rewards, terminated, truncated, infos = (_concatenate([r[i] for r in replies], sizes) for i in range(1, 5))
        if isinstance(self._views, Mapping):  # fresh arrays, in the worlds' key order
            observations: Any = {key: self._views[key].copy() for key in self._keys or self._views}
        else:
            observations = self._views.copy()
        return observations, rewards, terminated, truncated, infos

    def _world(self, world: int) -> tuple[int, int]:
        for j, shard in enumerate(self.shards):
            if world in shard:
                return j, world - shard.start
        raise IndexError(f"world {world} is out of range: expected 0 <= world < {self.shards[-1].stop}")

    def episode_log(self, world: int) -> Any:
        j, local = self._world(world)
        self._conns[j].send(("episode_log", local))
        return self._gather([j])[0]

    def seeds(self) -> np.ndarray:
        for conn in self._conns:
            conn.send(("seeds", None))
        return np.concatenate(self._gather())

    def cpu_time(self) -> float:
        return float(sum(self.cpu_times()))

    def cpu_times(self) -> list[float]:
        """Each worker's CPU seconds so far (shard 0, this process's, is left out: the caller counts it)."""
        for conn in self._conns[1:]:
            conn.send(("cpu_time", None))
        return [float(t) for t in self._gather(range(1, len(self.shards)))]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        remote = [conn for conn in self._conns if not isinstance(conn, _LocalShard)]
        for conn in remote:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for conn, process in zip(remote, self._processes, strict=False):
            try:
                if conn.poll(5.0):
                    conn.recv()
            except (EOFError, OSError):
                pass
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=1.0)
            conn.close()
