"""A 5-state chain MDP with known Q*, written into the replay as NEXT_STEP rows."""

import numpy as np

NUM_STATES, GAMMA = 5, 0.9  # state 4 is terminal; moving right from 3 pays 1


def q_star():
    """``[4, 2]`` optimal values of the non-terminal states (actions: 0 left, 1 right)."""
    v = GAMMA ** (3 - np.arange(4))  # V*(s) = Q*(s, right)
    left = GAMMA * v[np.maximum(np.arange(4) - 1, 0)]
    return np.stack([left, v], axis=1)


def one_hot(s):
    return np.eye(NUM_STATES, dtype=np.float32)[s]


def random_walk_rows(steps, seed, time_limit=8):
    """Rows (obs, action, reward, terminated, truncated, reset) of a uniformly random policy."""
    rng = np.random.default_rng(seed)
    rows, s, t, reset = [], rng.integers(0, 4), 0, False
    for _ in range(steps):
        if reset:  # the reset step: its observation is the previous episode's final one
            rows.append((one_hot(s), 0, 0.0, False, False, True))
            s, t, reset = rng.integers(0, 4), 0, False
            continue
        a = int(rng.integers(0, 2))
        s_next = s + 1 if a == 1 else max(s - 1, 0)
        term = s_next == 4
        t += 1
        trunc = (not term) and t >= time_limit
        rows.append((one_hot(s), a, float(term), term, trunc, False))
        s, reset = s_next, term or trunc
    return rows
