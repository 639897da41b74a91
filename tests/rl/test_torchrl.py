"""TorchRL's ``PettingZooWrapper`` (``use_mask=True``) on the four-vehicle ParallelEnv. Needs the ``rl`` extra."""

from __future__ import annotations

import numpy as np
import pytest

import gtpslam_env

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from torchrl.envs import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

HORIZON = 20
CONFIG = {"horizon": HORIZON}
LEAVE_ROAD = -0.5  # vehicle_0 at full yaw rate: off the road within the horizon


def _actions(n_agents: int) -> np.ndarray:
    actions = np.zeros((n_agents, 1), dtype=np.float32)
    actions[0] = LEAVE_ROAD
    return actions


def _wrapped(config: dict) -> PettingZooWrapper:
    # done_on_any=False: the episode goes on while any vehicle drives (TorchRL's default for a
    # ParallelEnv ends it when the first agent is done)
    return PettingZooWrapper(gtpslam_env.parallel_env(config=config), use_mask=True, done_on_any=False, seed=0)


@pytest.mark.parametrize("config", [CONFIG, {**CONFIG, "observation": "flat"}], ids=["dict", "flat"])
def test_specs_are_consistent(config):
    """TorchRL's own spec check (a short random rollout against the declared specs) passes."""
    env = _wrapped(config)
    torch.manual_seed(0)
    check_env_specs(env, seed=0)
    env.close()


def test_rollout_masks_agents_that_left_and_matches_the_parallel_env():
    """A rollout with vehicle_0 leaving the road: its mask drops at once, its termination is
    recorded at that step, the others are truncated at the horizon, and rewards equal the
    ParallelEnv's for the same seed and actions."""
    env = _wrapped(CONFIG)
    group = "vehicle"
    assert env.group_map == {group: [f"vehicle_{i}" for i in range(4)]}
    n = len(env.group_map[group])
    fixed = torch.as_tensor(_actions(n))

    def policy(td):
        td.set((group, "action"), fixed.clone())
        return td

    rollout = env.rollout(HORIZON, policy=policy, auto_reset=False, tensordict=env.reset(seed=5))
    assert rollout.batch_size == torch.Size([HORIZON])
    nxt = rollout["next", group]
    mask = nxt["mask"]  # (T, N): the agents still driving after each step
    left = int(torch.nonzero(~mask[:, 0])[0, 0])  # the step (0-based) at which vehicle_0 left
    assert left < HORIZON - 1
    assert not mask[left:, 0].any() and mask[: HORIZON - 1, 1:].all()
    assert nxt["terminated"][left, 0].item() and not nxt["truncated"][left, 0].item()
    assert nxt["truncated"][-1, 1:].all() and not nxt["terminated"][-1, 1:].any()
    assert rollout["next", "done"][-1].item() and not rollout["next", "done"][:-1].any()

    penv = gtpslam_env.parallel_env(config=CONFIG)
    penv.reset(seed=5)
    expected = np.zeros((HORIZON, n))
    for k in range(HORIZON):
        actions = _actions(n)
        rewards = penv.step({a: actions[i] for i, a in enumerate(penv.possible_agents) if a in penv.agents})[1]
        for i, agent in enumerate(penv.possible_agents):
            expected[k, i] = rewards.get(agent, 0.0)
    np.testing.assert_allclose(nxt["reward"][..., 0].numpy(), expected, rtol=1e-6, atol=1e-6)
    env.close()
