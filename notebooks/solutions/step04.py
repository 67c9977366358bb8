"""Worked solutions to the exercises of notebooks/04_replay_buffer.ipynb.

Each answer is worked out by hand (byte counts, modular arithmetic, a closed-form expectation);
tests/test_exercises.py checks them against platoon.replay's ReplayBuffer itself (its nbytes, its slots after the
pushes, a Monte Carlo estimate from its sample).
"""
import math


# ----- Exercise 1: the memory of a buffer for V = 8 observed vehicles -------------------------------------------------
def transition_bytes(vehicles: int = 8) -> int:
    """Bytes per stored transition: obs and next_obs (V x 5 float32 each), action (int64), reward (float32),
    terminated (bool). V = 5: 2 x 100 + 8 + 4 + 1 = 213; V = 8: 2 x 160 + 13 = 333."""
    return 2 * vehicles * 5 * 4 + 8 + 4 + 1


def buffer_bytes(vehicles: int = 8, capacity: int = 100_000) -> int:
    """capacity x transition_bytes: 33,300,000 bytes = 33.3 MB for V = 8 at the default 100,000 transitions."""
    return capacity * transition_bytes(vehicles)


# ----- Exercise 2: a ring whose capacity is not a multiple of the 4 agents -----------------------------------------
def ring_after(capacity: int = 10, n_agents: int = 4, steps: int = 4):
    """(slots, pos, len) after ``steps`` pushes of ``n_agents`` transitions into a buffer of ``capacity`` slots;
    slots[i] = (step, agent) of the transition in slot i, None if empty.

    Transition t = n_agents x step + agent goes to slot t mod capacity, so the newest transition written to a slot
    is the one that stays. N = 10, 4 steps: 16 transitions; slots 0-5 hold transitions 10-15 (step 2's agents 2-3,
    step 3's agents 0-3), slots 6-9 still hold 6-9 (step 1's agents 2-3, step 2's agents 0-1): one step's 4
    transitions can be split across the wrap. pos = 16 mod 10 = 6 (the oldest, next to be overwritten), len = 10."""
    slots = [None] * capacity
    total = n_agents * steps
    for t in range(total):
        slots[t % capacity] = divmod(t, n_agents)
    return slots, total % capacity, min(total, capacity)


# ----- Exercise 3: how many distinct transitions a minibatch holds ---------------------------------------------------
def distinct_in_minibatch(stored: int = 1000, batch_size: int = 128) -> tuple[float, float]:
    """(expected number of distinct transitions in a minibatch drawn uniformly with replacement, probability that
    all are distinct).

    Slot i is missed by all B draws with probability (1 - 1/n)^B, so E[distinct] = n (1 - (1 - 1/n)^B): for
    n = 1000, B = 128, 120.2 distinct, about 8 repeats per minibatch. All distinct (the birthday problem):
    prod_{k < B} (1 - k/n) = 0.0002: nearly every minibatch repeats a transition. With the 4,000 transitions stored
    when learning starts (step 5's warm-up, 1,000 env steps x 4 agents) it is 126.0 distinct and 0.13 without a
    repeat; with the 80,000 of a whole run 127.9 distinct and 0.90."""
    expected = stored * (1 - (1 - 1 / stored) ** batch_size)
    all_distinct = math.prod(1 - k / stored for k in range(batch_size))
    return expected, all_distinct
