"""Frame-efficient replay: stacks rebuilt at sample time equal the stacks the env produced.

The env is gymnasium's ``FrameStackObservation`` (through ``jaxdqn.host.atari.stack_frames``) over a
tiny env whose every frame names its env, episode and step, in a NEXT_STEP vector env; the
rows are written exactly as ``core`` writes them.
"""

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from test_replay import reference

from jaxdqn.host.atari import stack_frames
from jaxdqn.replay import make_replay, sum_tree

K = 4


class FrameEnv(gym.Env):
    """2x2 uint8 frames ``[[step, episode], [env, 7]]``; episodes end at random (terminated or
    truncated) after 1-9 steps."""

    observation_space = gym.spaces.Box(0, 255, (2, 2), np.uint8)
    action_space = gym.spaces.Discrete(3)

    def __init__(self, env_index):
        self.env_index, self.episode = env_index, -1

    def frame(self):
        return np.array([[self.t, self.episode % 256], [self.env_index, 7]], np.uint8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.episode = 0, self.episode + 1
        return self.frame(), {}

    def step(self, action):
        self.t += 1
        end = self.np_random.uniform() < 0.15 or self.t >= 9
        terminated = end and self.np_random.uniform() < 0.5
        return self.frame(), float(action), terminated, end and not terminated, {}


def play(replay, num_envs, steps, prioritized):
    """Step the stacked env ``steps`` times writing rows as ``core`` does; return the replay
    state and the stacked observations ``[T, E, 2, 2, K]`` and the row history."""
    vec = gym.vector.SyncVectorEnv(
        [lambda e=e: stack_frames(FrameEnv(e), K) for e in range(num_envs)], autoreset_mode=AutoresetMode.NEXT_STEP
    )
    rng = np.random.default_rng(1)
    obs, _ = vec.reset(seed=0)
    state = replay.init(obs[0])
    add = jax.jit(replay.add)
    sync = jax.jit(lambda s: replay.sync(s, whole=False)) if prioritized else None
    reset = np.zeros(num_envs, bool)
    seen, history = [], []
    for _ in range(steps):
        action = rng.integers(0, 3, num_envs)
        next_obs, reward, term, trunc, _ = vec.step(action)
        state = add(state, obs, action, reward.astype(np.float32), term, trunc, reset)
        if sync:
            state = sync(state)
        seen.append(obs)
        history.append(dict(reward=reward, term=term, trunc=trunc, reset=reset))
        reset, obs = term | trunc, next_obs
    return state, np.stack(seen), history


@pytest.mark.parametrize(("prioritized", "n_step"), [(False, 1), (False, 3), (True, 3)])
def test_rebuilt_stacks_equal_the_env_stacks_across_episodes_and_the_ring_wrap(prioritized, n_step):
    capacity, num_envs, steps, gamma = 30, 3, 95, 0.9
    replay = make_replay(
        capacity=capacity, num_envs=num_envs, n_step=n_step, gamma=gamma, prioritized=prioritized, frame_stack=K
    )
    state, seen, history = play(replay, num_envs, steps, prioritized)
    assert state.obs.shape == (capacity, num_envs, 2, 2) and state.obs.dtype == np.uint8  # one frame per row
    assert seen[:, :, 0, 0, :].max() > 0 and (seen[..., 0] != seen[..., -1]).any()  # stacks really differ
    batch = jax.jit(lambda s, k: replay.sample(s, k, 2048))(state, jax.random.key(3))
    drawn = np.asarray(batch.weight) > 0  # a uniform draw whose candidates all missed has weight 0
    assert drawn.mean() > 0.99
    batch = jax.tree.map(lambda x: np.asarray(x)[drawn], batch)
    index = batch.index
    slot, env = index // num_envs, index % num_envs
    times = steps - 1 - (steps - 1 - slot) % capacity
    assert times.min() >= steps - capacity + K - 1, "the K - 1 oldest rows of a wrapped ring are never drawn"
    starts = 0
    for i, (t, e) in enumerate(zip(times, env)):
        valid, _, _, boot = reference(history, capacity, n_step, gamma, t, e)
        assert valid
        np.testing.assert_array_equal(batch.obs_tm1[i], seen[t, e])
        np.testing.assert_array_equal(batch.obs_t[i], seen[boot, e])
        starts += bool((seen[t, e, 0, 0] < K - 1).any())
    assert starts > 50, "stacks padded at episode starts were checked"
    covered = {(t % capacity) for t in times}
    assert 0 in covered and capacity - 1 in covered, "rows on both sides of the ring's seam were drawn"


def test_prioritised_leaves_are_positive_exactly_on_sampleable_rows_after_the_wrap():
    capacity, num_envs = 30, 3
    replay = make_replay(capacity=capacity, num_envs=num_envs, prioritized=True, frame_stack=K)
    state, _, _ = play(replay, num_envs, 95, prioritized=True)
    leaves = np.asarray(sum_tree.get(state.priorities, np.arange(capacity * num_envs))).reshape(capacity, num_envs)
    valid = np.asarray(replay.valid_mask(state))
    np.testing.assert_array_equal(leaves > 0, valid)
    oldest = 95 % capacity
    assert not valid[[(oldest + j) % capacity for j in range(K - 1)]].any()
    whole = replay.sync(state._replace(cursor=state.cursor.at[1].add(-5)), whole=True)
    np.testing.assert_allclose(whole.priorities.nodes, state.priorities.nodes, rtol=1e-6)


def test_frame_stack_must_match_the_observations_last_axis():
    replay = make_replay(capacity=10, num_envs=1, frame_stack=4)
    with pytest.raises(ValueError, match=r"frame_stack=4 needs observations whose last axis stacks 4 frames"):
        replay.init(np.zeros((84, 84, 3), np.uint8))
    with pytest.raises(ValueError, match=r"frame_stack=0 must be an int in \[1, capacity=10\)"):
        make_replay(capacity=10, num_envs=1, frame_stack=0)


def test_replay_bytes_of_a_million_atari_rows_fit_in_7_5_gb():
    replay = make_replay(capacity=1_000_000, num_envs=1, frame_stack=K)
    shapes = jax.eval_shape(replay.init, jax.ShapeDtypeStruct((84, 84, K), np.uint8))
    total = sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(shapes))
    # per row: one 84x84 uint8 frame + one info record (action, reward, flags: 3 float32); the cursor
    assert total == 1_000_000 * (84 * 84 + 3 * 4) + 4
    assert total < 7.5e9
