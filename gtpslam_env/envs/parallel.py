"""The four-vehicle PettingZoo ``ParallelEnv``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from gtpslam_env.action import action_space, yaw_rate
from gtpslam_env.config import require_constant_speed, validate_config
from gtpslam_env.envs._estimator_hook import make_estimator_hook
from gtpslam_env.envs._online_hook import current_estimate, make_online_hook, online_run
from gtpslam_env.errors import ActionError, AgentKeyError, EpisodeOverError
from gtpslam_env.highway.scene import RENDER_MODES, HighwayScene
from gtpslam_env.log import EpisodeLog
from gtpslam_env.observation import (
    active_normalization,
    flat_layout,
    observation_space,
    observation_spaces,
    with_estimate,
)
from gtpslam_env.scenario import Scenario
from gtpslam_env.simulation import Simulation


class HighwayParallelEnv(ParallelEnv):
    """
    ## Description

    Four vehicles drive a straight 1 km, three-lane highway at a constant 30 m/s and
    interact: each is asked for lane changes during the episode (its lane plan) and pays
    for being close to the others. Each vehicle senses roadside landmarks (signs, poles)
    with a noisy range-bearing lidar and the other vehicles' planar positions in its own
    frame: the multi-agent SLAM benchmark of GTP-SLAM. The episode's log
    (:attr:`episode_log`) holds the ground truth and every vehicle's measurements, for the
    estimators. ``vehicle_0`` is the ego. Simulation and decisions run at 5 Hz
    (``dt = 0.2`` s); the motion model is the Euler Dubins step
    (:func:`gtpslam_env.dynamics.step`) with small process noise.

    ## Action Space

    Per agent ``Box(-max_yaw_rate, max_yaw_rate, (1,), float32)``: the yaw rate ω [rad/s]
    (default bound 0.5). Finite values outside the bound are clipped to it (the
    Gymnasium/PettingZoo ``Box`` convention); NaN or ±inf, a wrong shape, a missing or
    unknown agent key raise :class:`~gtpslam_env.highway.errors.ActionError` /
    :class:`~gtpslam_env.highway.errors.AgentKeyError`. Actions for agents that have
    already finished are ignored.

    ## Observation Space

    Per agent a ``Dict`` (``L`` landmarks, ``N`` vehicles, ``K`` the horizon, ``k`` the step of the
    state shown; float64 unless noted):

    | key              | shape    | content                                                     |
    |------------------|----------|-------------------------------------------------------------|
    | `state`          | (3,)     | the agent's own true state (px [m], py [m], θ [rad]); estimated, see Arguments |
    | `lane_target`    | (3,)     | (y_now [m], y_next [m], t_next [s]): see below             |
    | `progress`       | (1,)     | k / K: how far through the episode (0 at reset, 1 at the end) |
    | `landmarks`      | (L, 2)   | noisy (range [m], bearing [rad]) of landmark l, 0 if none   |
    | `landmarks_mask` | (L,)     | 1.0 if landmark l is within `sensing_range`/`field_of_view`, else 0.0 |
    | `vehicles`       | (N-1, 2) | noisy position of each other vehicle (index order) in the agent's frame |
    | `vehicles_mask`  | (N-1,)   | 1.0 while that vehicle is still driving (and sensed), else 0.0 |

    ``lane_target``: the agent's lane target y at step ``k`` (what the reward's lane term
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
    takes the agent from ``x_(k-1)`` to ``x_k`` pays

    ``r_k = w_p·Δx/(v·dt) − w_c·c_k/(c_k + c_½) − P_col·collision_k − P_off·off_road_k``

    - ``Δx/(v·dt)``: the progress along the road in step lengths (``cos θ``, about 1 per step
      when driving along the road); ``w_p = reward_progress_weight`` (default 1.0);
    - ``c_k``: the agent's stage cost in its own game objective
      (:func:`gtpslam_env.game.stage_costs`: squared whitened lane-tracking error, heading
      and yaw-rate effort, plus ``(1/(d·σ_b))²`` with every other driving vehicle; the
      ``sigma_*`` keys weight it), entering bounded: 0 for a perfect step, ``w_c/2`` at
      ``c = c_½``, below ``w_c`` always; ``w_c = reward_cost_weight`` (0.5),
      ``c_½ = reward_cost_scale`` (10.0). The raw ``c_k`` is ``info["stage_cost"]``;
    - ``P_col = collision_penalty`` (50.0) at a step with a collision, ``P_off =
      off_road_penalty`` (50.0) at a step with the centre off the road (once, since
      either ends the agent's episode by default).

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

    An agent is terminated when it collides with another vehicle
    (``terminate_on_collision``) or its centre leaves the road (``terminate_off_road``);
    it then leaves ``agents``, no longer senses or is sensed, and its logged state coasts
    with zero yaw rate. All agents are truncated at the horizon (default 166 steps: the
    1 km stretch at 30 m/s). Stepping after every agent finished raises
    :class:`~gtpslam_env.highway.errors.EpisodeOverError`, except a step with no actions
    (one per live agent: none), which returns five empty dicts (SuperSuit's ``black_death_v3``
    sends it). ``info[agent]`` holds
    ``"step"``, ``"collision"``, ``"off_road"`` and ``"stage_cost"`` (the agent's raw
    :func:`~gtpslam_env.game.stage_costs` of the step, see Rewards; 0.0 at reset); with
    ``config["estimator"]`` set, the last step's infos also carry ``"estimator"``: that
    estimator's metrics on the episode; with ``config["online_estimator"]`` set,
    the observer's info carries ``"estimate"`` (see Arguments).

    ## Arguments

    ```python
    import gtpslam_env
    env = gtpslam_env.parallel_env(config={"noise_std": 0.5}, render_mode="rgb_array")
    ```

    - `config`: overrides of :func:`gtpslam_env.config.default_config` (validated; a bad
      key or value raises :class:`~gtpslam_env.config.ConfigError`).
    - `render_mode`: `None`, `"human"` or `"rgb_array"` (an `(H, W, 3)` uint8 frame of
      `screen_height` × `screen_width`).

    Online estimation (the belief of the observer, ``config["observer"]``, default ``vehicle_0``):

    - `config["online_estimator"]`: `None` (default) or a name in
      :func:`estimators.names` of kind online (e.g. `"gtp-slam-online"`, `"bundle-adjustment-online"`),
      with `config["online_estimator_options"]` (a dict) for it; an unknown name or option
      raises :class:`~gtpslam_env.config.ConfigError` when the env is built. The estimator is
      restarted at each reset and fed the observer's returns of every step (step 0's at reset)
      exactly as the episode log holds them, so its final estimate is
      :func:`estimators.run` of :attr:`episode_log` (:meth:`online_run` gives that run:
      final estimate, filtered trajectory, latencies), also after an episode that ended early:
      both tell the estimator the objectives of the whole configured horizon at step 0
      (``estimators.run`` rebuilds them from the log's config and seed). While the observer drives,
      ``info[observer]["estimate"]`` (at reset and every step) holds ``"step"`` ``k``,
      ``"states"`` ``(N, 3)`` (every vehicle's estimated ``x_k``), ``"landmarks"`` ``(L, 2)``
      (the map so far: slot ``l`` is landmark ``l``, zeros until it is returned) with
      ``"landmarks_mask"`` ``(L,)`` int8, ``"latency"`` [s] of the update, ``"converged"`` (an
      update that fails to converge keeps the last estimate, and the episode goes on) and
      ``"failed_updates"`` (how many updates so far did not converge); fixed shapes, so vector
      envs stack them.
    - `config["ego_observation"]`: `"true"` (default) or `"estimate"` (needs an online
      estimator): the observer's `state` and `vehicles` entries (dict and flat alike) then come
      from the estimate instead of the truth and the returns: its estimated state and every
      other vehicle's estimated position in its estimated frame, for every vehicle
      (`vehicles_mask` still marks the vehicles sensed at that step), so a policy can be
      trained on its own belief. The other agents' observations are unchanged.

    ## Example

    >>> import gtpslam_env
    >>> from agents import LaneKeepingAgent
    >>> env = gtpslam_env.parallel_env(config={"noise_std": 0.5})
    >>> observations, infos = env.reset(seed=0)
    >>> drivers = {agent: LaneKeepingAgent(env.scenario, i) for i, agent in enumerate(env.possible_agents)}
    >>> while env.agents:
    ...     actions = {agent: drivers[agent](observations[agent]) for agent in env.agents}
    ...     observations, rewards, terminations, truncations, infos = env.step(actions)
    >>> log = env.episode_log
    >>> log.states.shape, log.controls.shape
    ((4, 167, 3), (4, 166))
    >>> env.close()
    """

    metadata = {
        "name": "gtpslam_env_highway_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 5,
        "is_parallelizable": True,
    }

    def __init__(self, config: Mapping[str, Any] | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode = {render_mode!r} is invalid: expected None, 'human' or 'rgb_array'")
        cfg = validate_config(config)
        require_constant_speed(cfg, "the PettingZoo env (gtpslam_env.envs.parallel; the Gymnasium env has it)")
        self.sim = Simulation(cfg)
        self.scene = HighwayScene(cfg, render_mode)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": cfg["render_fps"]}
        self.possible_agents = list(self.sim.agent_names)
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self.observation_spaces = {a: observation_space(cfg) for a in self.possible_agents}
        self.action_spaces = {a: action_space(cfg["max_yaw_rate"]) for a in self.possible_agents}
        state_box = observation_spaces({**cfg, "normalize_observation": False})["state"]  # state() is physical
        n = len(self.possible_agents)
        self.state_space = spaces.Box(np.tile(state_box.low, (n, 1)), np.tile(state_box.high, (n, 1)), dtype=np.float64)
        self._max_yaw_rate = float(cfg["max_yaw_rate"])
        self._flat = cfg["observation"] == "flat"
        self._estimator = make_estimator_hook(cfg)
        self._online = make_online_hook(cfg)
        self._observer = self.possible_agents[cfg["observer"]]
        self._estimate_observation = cfg["ego_observation"] == "estimate"
        self._layout = flat_layout(cfg) if self._flat else None
        self._norm = active_normalization(cfg)
        self._who = {a: f"actions[{a!r}]" for a in self.possible_agents}

    def observation_space(self, agent: str) -> spaces.Space:
        """The observation space of ``agent`` (the same object on every call)."""
        try:
            return self.observation_spaces[agent]
        except (KeyError, TypeError):
            raise AgentKeyError(f"unknown agent {agent!r}: expected one of {self.possible_agents}") from None

    def action_space(self, agent: str) -> spaces.Box:
        """The action space of ``agent`` (the same object on every call, so seeding it sticks)."""
        try:
            return self.action_spaces[agent]
        except (KeyError, TypeError):
            raise AgentKeyError(f"unknown agent {agent!r}: expected one of {self.possible_agents}") from None

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
        """Start an episode (``seed``: the scenario's seed; ``options`` are accepted and unused)."""
        sim = self.sim
        sim.start(seed)
        self.scene.attach(sim)
        self.agents = list(self.possible_agents)
        frame = sim.frame
        collision, off_road = sim.collision.tolist(), sim.off_road.tolist()
        if self._flat:
            observations = {a: frame.flat[i] for a, i in self._index.items()}
        else:
            observations = {a: frame.observation(i) for a, i in self._index.items()}
        # the same keys as a step's infos (TorchRL's PettingZooWrapper sizes its info spec from these)
        infos = {
            a: {"step": 0, "collision": collision[i], "off_road": off_road[i], "stage_cost": 0.0}
            for a, i in self._index.items()
        }
        if self._online is not None:
            self._online.start(sim)
            self._add_estimate(observations, infos)
        if self.render_mode == "human":
            self.scene.render()
        return observations, infos

    def _add_estimate(self, observations: dict[str, Any], infos: dict[str, dict[str, Any]]) -> None:
        """The observer's ``info["estimate"]`` and, with ``ego_observation="estimate"``, its estimated observation."""
        agent = self._observer
        if agent not in infos:
            return  # the observer finished earlier: the estimator still runs, nobody to tell
        infos[agent]["estimate"] = self._online.info()
        if self._estimate_observation:
            i = self._index[agent]
            observations[agent] = with_estimate(observations[agent], self._online.states, i, self._layout, self._norm)

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply one yaw rate per live agent (see the class docstring) and advance 5 Hz."""
        if not self.agents:
            if self.sim.scenario is None:
                raise EpisodeOverError("step before reset: call reset() to start an episode")
            if isinstance(actions, Mapping) and not actions:
                return {}, {}, {}, {}, {}  # the live agents' actions, none: SuperSuit's black_death_v3 sends it
            raise EpisodeOverError(
                f"the episode is over (every agent finished by step {self.sim.k}): call reset() first"
            )
        out = self.sim.step(self._controls(actions))
        frame = self.sim.frame
        k = out.step
        costs, step_rewards = out.costs.tolist(), out.rewards.tolist()
        flat = frame.flat
        collision, off_road, terminated = out.collision.tolist(), out.off_road.tolist(), out.terminated.tolist()
        truncated = out.truncated
        observations, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        live = []
        for agent in self.agents:
            i = self._index[agent]
            observations[agent] = frame.observation(i) if flat is None else flat[i]
            rewards[agent] = step_rewards[i]
            terminations[agent] = terminated[i]
            truncations[agent] = truncated
            infos[agent] = {"step": k, "collision": collision[i], "off_road": off_road[i], "stage_cost": costs[i]}
            if not (terminated[i] or truncated):
                live.append(agent)
        self.agents = live
        if self._online is not None:
            self._online.step(self.sim)
            self._add_estimate(observations, infos)
        if not live and self._estimator is not None:
            metrics = self._estimator(self.sim.episode_log)
            for info in infos.values():
                info["estimator"] = metrics
        if self.render_mode == "human":
            self.scene.render()
        return observations, rewards, terminations, truncations, infos

    def _controls(self, actions: Mapping[str, Any]) -> np.ndarray:
        if not isinstance(actions, Mapping):
            raise ActionError(
                f"actions = {actions!r} is a {type(actions).__name__}: expected a dict with one action per live agent "
                f"({self.agents})"
            )
        controls = np.zeros(len(self.possible_agents))
        m = self._max_yaw_rate
        for agent in self.agents:
            try:
                action = actions[agent]
            except KeyError:
                raise AgentKeyError(
                    f"no action for agent {agent!r}: expected one action per live agent {self.agents}"
                ) from None
            controls[self._index[agent]] = yaw_rate(action, m, self._who[agent])
        if len(actions) == len(self.agents):
            return controls  # exactly the live agents
        for key in actions:
            if key not in self._index:
                raise AgentKeyError(
                    f"unknown agent {key!r} in actions: expected the live agents {self.agents} "
                    f"(possible agents: {self.possible_agents})"
                )
        return controls

    @property
    def config(self) -> dict[str, Any]:
        """The validated config (defaults merged with the overrides)."""
        return self.sim.config

    @property
    def scenario(self) -> Scenario | None:
        """The current episode's :class:`~gtpslam_env.scenario.Scenario` (``None`` before the first reset)."""
        return self.sim.scenario

    @property
    def episode_log(self) -> EpisodeLog:
        """The :class:`~gtpslam_env.log.EpisodeLog` of the current episode so far."""
        return self.sim.episode_log

    @property
    def online_estimate(self) -> dict[str, Any] | None:
        """The online estimator's current estimate (what ``info[observer]["estimate"]`` holds;
        ``None`` without ``config["online_estimator"]`` or before the first reset)."""
        return current_estimate(self._online)

    def online_run(self) -> Any:
        """The online estimator's :class:`~estimators.online.OnlineRun` of the episode so far: the
        final estimate (of ``episode_log.problem()``), the filtered trajectory and every update's latency."""
        return online_run(self._online, self.sim)

    def state(self) -> np.ndarray:
        """The global state: every vehicle's true state ``(N, 3)`` in metres and radians, whatever
        ``config["normalize_observation"]`` (for centralised critics)."""
        if self.sim.states is None:
            raise EpisodeOverError("no episode yet: call reset() first")
        return self.sim.states.copy()

    def render(self) -> np.ndarray | None:
        """Draw the scene (see :class:`gtpslam_env.highway.HighwayScene`): an ``(H, W, 3)`` uint8
        array (``"rgb_array"``), a window (``"human"``)."""
        return self.scene.render()

    def close(self) -> None:
        """Close the viewer, if any (safe to call twice)."""
        self.scene.close()
