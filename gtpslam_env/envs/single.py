"""The ego's single-agent Gymnasium env (``gym.make("gtpslam_env/Highway-v0")``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from gtpslam_env.action import env_action_space, speed_channel_action, yaw_rate
from gtpslam_env.batch import opponent_yaw_rates
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.envs._estimator_hook import make_estimator_hook
from gtpslam_env.envs._online_hook import current_estimate, make_online_hook, online_run
from gtpslam_env.errors import EpisodeOverError
from gtpslam_env.game import Game
from gtpslam_env.highway.scene import RENDER_MODES, HighwayScene
from gtpslam_env.log import EpisodeLog
from gtpslam_env.observation import active_normalization, flat_layout, observation_space, with_estimate
from gtpslam_env.opponents import act, batch_opponent, has_batch_opponent, make_opponent, opponent_class
from gtpslam_env.scenario import Scenario
from gtpslam_env.simulation import Simulation


def _online_hook(cfg: dict[str, Any]) -> Any:
    if cfg["ego_observation"] == "estimate" and cfg["observer"] != 0:
        raise ConfigError(
            f"config['ego_observation'] = 'estimate' with config['observer'] = {cfg['observer']}: the Gymnasium "
            "env's ego is vehicle_0, so its observation can carry only its own estimate: expected observer 0"
        )
    return make_online_hook(cfg)


class HighwaySlamEnv(gym.Env):
    """
    ## Description

    The ego vehicle (``vehicle_0``) drives a straight 1 km, three-lane highway at a
    constant 30 m/s among three other vehicles, which are driven by an opponent policy
    (``config["opponent"]``, see :mod:`gtpslam_env.opponents`). The default,
    ``"feedback"``, plays each vehicle's feedback Nash strategy of the game's LQ
    approximation around its open-loop equilibrium, on the true states, so the opponents
    react to what the ego actually does; ``"open-loop"`` replays the open-loop equilibrium plan
    (blind to the ego); ``"receding"`` re-solves a short-horizon game every few steps;
    ``"lane-keeping"``, ``"random"`` and ``None`` (straight driving) are scripted. Every vehicle is
    asked for lane changes during the episode (its lane plan) and pays for being close to
    the others. The ego senses roadside landmarks with a noisy range-bearing lidar and the
    other vehicles' planar positions in its own frame. ``env.unwrapped.episode_log`` holds
    the ground truth and every vehicle's measurements, for the estimators. Simulation and
    decisions run at 5 Hz (``dt = 0.2`` s); the motion model is the Euler Dubins step
    (:func:`gtpslam_env.dynamics.step`) with small process noise. The simulator is
    :class:`gtpslam_env.simulation.Simulation` (``env.unwrapped.sim``); frames are drawn by
    highway-env's viewer (:class:`gtpslam_env.highway.HighwayScene`), and Gymnasium's
    ``RecordVideo`` works as usual.

    ## Action Space

    ``Box(-max_yaw_rate, max_yaw_rate, (1,), float32)``: the ego's yaw rate ω [rad/s]
    (default bound 0.5). Finite values outside the bound are clipped to it (the
    Gymnasium ``Box`` convention); NaN or ±inf and wrong shapes raise
    :class:`~gtpslam_env.highway.errors.ActionError`.

    ## Observation Space

    A ``Dict`` (``L`` landmarks, ``N`` vehicles, ``K`` the horizon, ``k`` the step of the
    state shown; float64 unless noted):

    | key              | shape    | content                                                     |
    |------------------|----------|-------------------------------------------------------------|
    | `state`          | (3,)     | the ego's true state (px [m], py [m], θ [rad]); estimated, see Arguments |
    | `lane_target`    | (3,)     | (y_now [m], y_next [m], t_next [s]): see below             |
    | `progress`       | (1,)     | k / K: how far through the episode (0 at reset, 1 at the end) |
    | `landmarks`      | (L, 2)   | noisy (range [m], bearing [rad]) of landmark l, 0 if none   |
    | `landmarks_mask` | (L,)     | 1.0 if landmark l is within `sensing_range`/`field_of_view`, else 0.0 |
    | `vehicles`       | (N-1, 2) | noisy position of vehicles 1..N-1 in the ego's frame |
    | `vehicles_mask`  | (N-1,)   | 1.0 while that vehicle is still driving (and sensed), else 0.0 |

    ``lane_target``: the ego's lane target y at step ``k`` (what the reward's lane term
    charges), the target of its next lane change, and the time until that change,
    ``(k_next − k)·dt``; with no change left, ``y_next = y_now`` and ``t_next = (K − k)·dt``.

    Normalised by default (``config["normalize_observation"] = True``, as highway-env's
    observations are): every entry a policy gets is ``(value − offset) / scale`` with
    constants from the config (:func:`gtpslam_env.observation.normalization`; ``W`` the road's
    width ``lanes_count·lane_width``, ``y_c`` its centre line, default values in brackets):
    ``state`` x by ``road_length/2`` about ``road_length/2`` (500 m), y by ``W/2`` (6 m) about
    ``y_c``, θ by π; ``lane_target`` y's as ``state``'s y, ``t_next`` by ``K·dt``;
    ``landmarks`` range by ``sensing_range`` (100 m; the road length when unlimited), bearing by
    π; ``vehicles`` x by 5 s of driving at the fastest speed or ``vehicle_sensing_range`` if
    shorter (150 m), y by ``W`` (12 m); ``progress`` and the masks as they are. So the road's
    edges are y = ±1 and the entries are about [−1, 1]; the space's bounds are scaled alike.
    ``normalize_observation = False`` gives the units of the table above;
    :func:`gtpslam_env.observation.physical` turns an observation back into them.

    With ``config["observation"] = "flat"`` the observation is instead one float32 ``Box``
    of ``7 + 3·L + 3·(N−1)`` entries (76 by default; the same space for every agent): the
    keys above in that order, each flattened in C order, masks as 0.0/1.0
    (``[state | lane_target | progress | landmarks | landmarks_mask | vehicles | vehicles_mask]``).
    :func:`gtpslam_env.observation.unflatten` turns it back into the dict;
    :func:`gtpslam_env.observation.flat_layout` gives each key's slice.

    ## Rewards

    One definition for both front ends (:func:`gtpslam_env.reward.rewards`). The step that
    takes the ego from ``x_(k-1)`` to ``x_k`` pays

    ``r_k = w_p·Δx/(v·dt) − w_c·c_k/(c_k + c_½) − P_col·collision_k − P_off·off_road_k``

    - ``Δx/(v·dt)``: the progress along the road in step lengths (``cos θ``, about 1 per step
      when driving along the road); ``w_p = reward_progress_weight`` (default 1.0);
    - ``c_k``: the ego's stage cost in its own game objective
      (:func:`gtpslam_env.game.stage_costs`: squared whitened lane-tracking error, heading
      and yaw-rate effort, plus ``(1/(d·σ_b))²`` with every other driving vehicle; the
      ``sigma_*`` keys weight it), entering bounded: 0 for a perfect step, ``w_c/2`` at
      ``c = c_½``, below ``w_c`` always; ``w_c = reward_cost_weight`` (0.5),
      ``c_½ = reward_cost_scale`` (10.0). The raw ``c_k`` is ``info["stage_cost"]``;
    - ``P_col = collision_penalty`` (50.0) at a step with a collision, ``P_off =
      off_road_penalty`` (50.0) at a step with the centre off the road (once, since
      either ends the ego's episode by default).

    A driving step facing forward thus earns between about ``1 − w_c`` and 1, so finishing
    the stretch beats ending early. Measured on the Gymnasium env (seeds 0–2): the
    lane-keeping ego finishes with 128–132; constant yaw rates and the random policy leave
    the road within 5–139 steps with −48 to +36; an ego steering into its neighbour crashes
    within 3–5 steps with about −48.

    ## Starting State

    Vehicles start at the config's lanes and x offsets, perturbed per seed by
    ``initial_state_std`` (default σ = 1 m, 0.2 m, 0.01 rad). The landmark layout is
    drawn per seed. Process and sensor noise come from independent streams of the seed.

    ## Episode End

    Terminated when the ego collides with another vehicle (``terminate_on_collision``)
    or its centre leaves the road (``terminate_off_road``). Truncated at the horizon
    (default 166 steps: the 1 km stretch at 30 m/s; the registration's
    ``max_episode_steps`` is that default horizon, so with a longer configured horizon pass
    ``max_episode_steps=`` to ``gym.make`` too, or ``TimeLimit`` cuts the episode short).
    Another vehicle that finishes leaves the game (not sensed, no collisions). Stepping
    after the end raises
    :class:`~gtpslam_env.highway.errors.EpisodeOverError`. ``info`` holds ``"step"``,
    ``"collision"``, ``"off_road"`` and, after a step, ``"stage_cost"`` (the ego's raw
    :func:`~gtpslam_env.game.stage_costs`, see Rewards); with ``config["estimator"]`` set,
    the last step's info also carries ``"estimator"``: that estimator's metrics on the episode;
    with ``config["online_estimator"]`` set, every info carries ``"estimate"`` (see Arguments).

    ## Arguments

    ```python
    import gymnasium as gym, gtpslam_env
    env = gym.make("gtpslam_env/Highway-v0", config={"noise_std": 0.5}, render_mode="rgb_array")
    ```

    - `config`: overrides of :func:`gtpslam_env.config.default_config` (validated; a bad
      key or value raises :class:`~gtpslam_env.config.ConfigError`).
    - `render_mode`: `None`, `"human"` or `"rgb_array"` (an `(H, W, 3)` uint8 frame of
      `screen_height` × `screen_width`).

    Online estimation (the ego's belief):

    - `config["online_estimator"]`: `None` (default) or a name in
      :func:`estimators.names` of kind online (e.g. `"gtp-slam-online"`, `"bundle-adjustment-online"`),
      with `config["online_estimator_options"]` (a dict) for it; an unknown name or option
      raises :class:`~gtpslam_env.config.ConfigError` when the env is built. The estimator is
      restarted at each reset and fed the returns of ``config["observer"]`` (the ego by
      default) of every step (step 0's at reset) exactly as the episode log holds them, so its
      final estimate is :func:`estimators.run` of ``env.unwrapped.episode_log``
      (``env.unwrapped.online_run()`` gives that run: final estimate, filtered trajectory,
      latencies), also after an episode that ended early: both tell the estimator the
      objectives of the whole configured horizon at step 0 (``estimators.run`` rebuilds them from
      the log's config and seed). ``info["estimate"]`` (at reset and every step) holds ``"step"`` ``k``,
      ``"states"`` ``(N, 3)`` (every vehicle's estimated ``x_k``), ``"landmarks"`` ``(L, 2)``
      (the map so far: slot ``l`` is landmark ``l``, zeros until it is returned) with
      ``"landmarks_mask"`` ``(L,)`` int8, ``"latency"`` [s] of the update, ``"converged"`` (an
      update that fails to converge keeps the last estimate, and the episode goes on) and
      ``"failed_updates"`` (how many updates so far did not converge); fixed shapes, so vector
      envs stack them.
    - `config["ego_observation"]`: `"true"` (default) or `"estimate"` (needs an online
      estimator and ``observer`` 0): the observation's `state` and `vehicles` entries (dict
      and flat alike) then come from the estimate instead of the truth and the returns: the
      ego's estimated state and every other vehicle's estimated position in its estimated
      frame, for every vehicle (`vehicles_mask` still marks the vehicles sensed at that step),
      so a policy can be trained on its own belief. The opponents still act on their own observations.

    Many worlds at once: ``gym.make_vec("gtpslam_env/Highway-v0", num_envs=B,
    vectorization_mode="vector_entry_point")`` (:class:`gtpslam_env.envs.vector.HighwayVectorEnv`)
    steps ``B`` of this env's worlds in one array call, with the same transitions per seed.

    ## Example

    >>> import gymnasium as gym, gtpslam_env
    >>> from agents import LaneKeepingAgent
    >>> env = gym.make("gtpslam_env/Highway-v0", config={"noise_std": 0.5})
    >>> observation, info = env.reset(seed=0)
    >>> ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
    >>> done, episode_return = False, 0.0
    >>> while not done:
    ...     observation, reward, terminated, truncated, info = env.step(ego(observation))
    ...     episode_return += reward
    ...     done = terminated or truncated
    >>> info["step"], info["collision"], info["off_road"]
    (166, False, False)
    >>> env.unwrapped.episode_log.states.shape
    (4, 167, 3)
    >>> env.close()
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 5}

    def __init__(self, config: Mapping[str, Any] | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode = {render_mode!r} is invalid: expected None, 'human' or 'rgb_array'")
        self.render_mode = render_mode
        self._overrides: dict[str, Any] = dict(config or {})
        self.env_config = validate_config(config)
        self._opponents: list = []
        self.scene: HighwayScene | None = None
        self._pending: dict[str, Any] | None = None
        self._build(self.env_config, make_estimator_hook(self.env_config), _online_hook(self.env_config))
        self.observation_space = observation_space(self.env_config)
        self.action_space = env_action_space(self.env_config)

    def _build(self, cfg: dict[str, Any], estimator: Any, online: Any) -> None:
        opponent_class(cfg["opponent"])  # fail now on an unknown or unavailable opponent
        if self.scene is not None:
            self.scene.close()
        self.sim = Simulation(cfg)
        self.scene = HighwayScene(cfg, self.render_mode)
        self._estimator = estimator
        self._online = online
        self._batch_opponents = None
        self._world_actions = None
        self._predicts = False
        self._estimate_observation = cfg["ego_observation"] == "estimate"
        self._max_yaw_rate = float(cfg["max_yaw_rate"])
        self._speed_channel = cfg["longitudinal"] == "acceleration"
        self._max_acceleration = float(cfg["max_acceleration"])
        self.metadata = {**type(self).metadata, "render_fps": cfg["render_fps"]}

    def configure(self, config: Mapping[str, Any] | None) -> None:
        """Change config keys; they take effect at the next reset.

        Keys that would change the observation or action space raise
        :class:`~gtpslam_env.config.ConfigError`: make a new environment for those.
        """
        if not config:
            return
        merged = {**self._overrides, **config}
        new = validate_config(merged)
        if observation_space(new) != self.observation_space or new["max_yaw_rate"] != self.env_config["max_yaw_rate"]:
            raise ConfigError(
                f"configure({dict(config)!r}) would change the observation or action spaces: "
                "expected keys that keep them; create a new environment instead"
            )
        opponent_class(new["opponent"])  # fail now, not at the next reset
        self._pending_estimator = make_estimator_hook(new)
        self._pending_online = _online_hook(new)
        self._overrides, self.env_config, self._pending = merged, new, new

    @property
    def config(self) -> dict[str, Any]:
        """The validated config (defaults merged with the overrides)."""
        return self.env_config

    @property
    def scenario(self) -> Scenario | None:
        """The current episode's :class:`~gtpslam_env.scenario.Scenario` (``None`` before the first reset)."""
        return self.sim.scenario

    @property
    def game(self) -> Game:
        """The drivers' true game of the current episode."""
        return self.sim.game

    @property
    def episode_log(self) -> EpisodeLog:
        """The :class:`~gtpslam_env.log.EpisodeLog` of the current episode so far."""
        return self.sim.episode_log

    @property
    def online_estimate(self) -> dict[str, Any] | None:
        """The online estimator's current estimate (what ``info["estimate"]`` holds; ``None``
        without ``config["online_estimator"]`` or before the first reset)."""
        return current_estimate(self._online)

    def online_run(self) -> Any:
        """The online estimator's :class:`~estimators.online.OnlineRun` of the episode so far: the
        final estimate (of ``episode_log.problem()``), the filtered trajectory and every update's latency."""
        return online_run(self._online, self.sim)

    @property
    def states(self) -> np.ndarray | None:
        """Every vehicle's true state ``(N, 3)`` now (``None`` before the first reset); with the speed channel
        ``(N, 4)``, the pose and the current speed (:attr:`gtpslam_env.simulation.Simulation.world_states`)."""
        if self.sim.states is None:
            return None
        return self.sim.world_states

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray] | np.ndarray, dict[str, Any]]:
        """Start an episode (``seed``: the scenario's seed; ``options`` are accepted and unused)."""
        super().reset(seed=seed)
        if self._pending is not None:
            self._build(self._pending, self._pending_estimator, self._pending_online)
            self._pending = None
        sim, cfg = self.sim, self.env_config
        scenario = sim.start(seed)
        self.scene.attach(sim)
        if has_batch_opponent(cfg["opponent"]):
            # the built-in opponents: all of them in one call (the vector env's batched form, one world)
            if self._batch_opponents is None:
                self._batch_opponents = batch_opponent(cfg["opponent"], cfg, 1, **cfg["opponent_options"])
                # its one-world form where it has one (the same numbers, fewer array calls)
                self._world_actions = getattr(self._batch_opponents, "world_actions", None)
            self._batch_opponents.start(0, scenario)
            self._opponents = []
            # the drivers that predict the ego by what it does are told the controls of the step before
            self._predicts = bool(getattr(self._batch_opponents, "predicts_external", False))
        else:
            self._batch_opponents = None
            self._world_actions = None
            self._predicts = False
            self._opponents = [
                make_opponent(cfg["opponent"], scenario, i, **cfg["opponent_options"]) for i in range(1, sim.n_vehicles)
            ]
        # every vehicle's controls at the step before (NaN: none yet), for the drivers that predict the ego
        self._applied = np.full((sim.n_vehicles, 2) if self._speed_channel else sim.n_vehicles, np.nan)
        self._flat = cfg["observation"] == "flat"
        self._layout = flat_layout(cfg) if self._flat else None
        self._norm = active_normalization(cfg)
        info = {"step": 0, "collision": bool(sim.collision[0]), "off_road": bool(sim.off_road[0])}
        if self._online is not None:
            self._online.start(sim)
            info["estimate"] = self._online.info()
        if self.render_mode == "human":
            self.scene.render()
        return self._ego_observation(), info

    def _ego_observation(self) -> dict[str, np.ndarray] | np.ndarray:
        frame = self.sim.frame
        observation = frame.flat[0] if self._flat else frame.observation(0)
        if self._estimate_observation:
            return with_estimate(observation, self._online.states, 0, self._layout, self._norm)
        return observation

    def step(self, action: Any) -> tuple[dict[str, np.ndarray] | np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the ego's yaw rate (the opponents act on their own observations) and advance 5 Hz."""
        sim = self.sim
        if sim.scenario is None:
            raise EpisodeOverError("step before reset: call reset() to start an episode")
        if sim.done:
            raise EpisodeOverError(f"the episode is over (it ended at step {sim.k}): call reset() first")
        m = self._max_yaw_rate
        if self._speed_channel:
            return self._step_speed_channel(action)
        controls = np.zeros(sim.n_vehicles)
        controls[0] = yaw_rate(action, m, "action")
        frame, active, k, states = sim.frame, sim.active, sim.k, sim.states
        if self._batch_opponents is not None:
            actions = self._batch_actions(k, states, active)
            rates = opponent_yaw_rates(actions[1:], m)
            controls[1:] = rates if sim.all_active else np.where(active[1:], rates, 0.0)
        for i, policy in enumerate(self._opponents, start=1):
            if active[i]:
                observation = frame.observation(i)
                action = act(policy, observation, k, states)
                controls[i] = yaw_rate(action, m, f"the action of opponent vehicle_{i}")
        self._applied = controls
        return self._after_step(sim.step(controls))

    def _batch_actions(self, k: int, states: np.ndarray, active: np.ndarray) -> np.ndarray:
        """The batched opponents' actions at step ``k`` (every vehicle's row; the ego's is ignored), told the
        controls of the step before when they predict the ego by what it does."""
        if self._world_actions is not None:
            if self._predicts:
                return self._world_actions(k, states, active, applied=self._applied)
            return self._world_actions(k, states, active)
        before = {"applied": self._applied[None]} if self._predicts else {}
        return self._batch_opponents.actions(np.array([k]), states[None], active[None], **before)[0]

    def _step_speed_channel(self, action: Any):
        """:meth:`step` with the speed channel: every action is (yaw rate, acceleration) (the ego's must be;
        an opponent's ``(1,)`` action, as the scripted drivers give, is a yaw rate at zero acceleration)."""
        sim, m, a_max = self.sim, self._max_yaw_rate, self._max_acceleration
        controls = np.zeros((sim.n_vehicles, 2))
        controls[0] = speed_channel_action(action, m, a_max, "action")
        frame, active, k = sim.frame, sim.active, sim.k
        world = sim.world_states
        if self._batch_opponents is not None:
            actions = self._batch_actions(k, world, active)
            actions = np.asarray(actions, dtype=np.float32).astype(np.float64)
            if actions.ndim == 1:  # a yaw rate only: the scripted drivers keep their speed
                actions = np.stack([actions, np.zeros_like(actions)], axis=1)
            controls[1:, 0] = np.clip(actions[1:, 0], -m, m)
            controls[1:, 1] = np.clip(actions[1:, 1], -a_max, a_max)
            if not sim.all_active:
                controls[1:] = np.where(active[1:, None], controls[1:], 0.0)
        for i, policy in enumerate(self._opponents, start=1):
            if active[i]:
                action_i = np.asarray(act(policy, frame.observation(i), k, world))
                who = f"the action of opponent vehicle_{i}"
                if action_i.size == 1:
                    controls[i, 0] = yaw_rate(action_i, m, who)
                else:
                    controls[i] = speed_channel_action(action_i, m, a_max, who)
        self._applied = controls
        return self._after_step(sim.step(controls))

    def _after_step(self, out):
        sim = self.sim
        terminated = bool(out.terminated[0])
        if terminated:
            sim.done = True  # the ego's episode ends even if others still drive
        info = {
            "step": out.step,
            "collision": bool(out.collision[0]),
            "off_road": bool(out.off_road[0]),
            "stage_cost": float(out.costs[0]),
        }
        if self._online is not None:
            self._online.step(sim)
            info["estimate"] = self._online.info()
        if (terminated or out.truncated) and self._estimator is not None:
            info["estimator"] = self._estimator(sim.episode_log)
        if self.render_mode == "human":
            self.scene.render()
        return self._ego_observation(), float(out.rewards[0]), terminated, out.truncated, info

    def render(self) -> np.ndarray | None:
        """Draw the scene (see :class:`gtpslam_env.highway.HighwayScene`): an ``(H, W, 3)`` uint8
        array (``"rgb_array"``), a window (``"human"``)."""
        return self.scene.render()

    def close(self) -> None:
        """Close the viewer, if any (safe to call twice)."""
        self.scene.close()
