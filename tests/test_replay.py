"""Tests of platoon/replay.py: ring order, uniform sampling, seeding, resume, memory, input checks.

Transitions carry identifiable values (reward = a marker k, obs filled with k, ...) so that what the buffer
keeps and returns is checked against hand computation.
"""
import pickle
import tracemalloc

import numpy as np
import pytest
import torch

from platoon.replay import DEFAULTS, Batch, ReplayBuffer

SHAPE = (5, 5)  # V = 5 vehicles × (presence, x, y, vx, vy)


def transition(k):
    """Transition number k: obs = k, next_obs = k + 0.5, action k mod 5, reward k, terminated every 3rd."""
    return (np.full(SHAPE, k, np.float32), k % 5, float(k), np.full(SHAPE, k + 0.5, np.float32), k % 3 == 0)


def transitions(ks):
    """The transitions ks as one batch push (obs of shape (B, 5, 5))."""
    cols = zip(*(transition(k) for k in ks))
    return tuple(np.array(c) for c in cols)


def filled(n, capacity=None, seed=0):
    buf = ReplayBuffer(capacity or n, SHAPE, seed=seed)
    buf.push(*transitions(range(n)))
    return buf


def assert_rows_consistent(batch):
    """Every field of a sampled row belongs to the same transition k = reward."""
    k = batch.reward
    np.testing.assert_array_equal(batch.obs, np.broadcast_to(k[:, None, None], batch.obs.shape))
    np.testing.assert_array_equal(batch.next_obs, np.broadcast_to(k[:, None, None] + 0.5, batch.obs.shape))
    np.testing.assert_array_equal(batch.action, k.astype(int) % 5)
    np.testing.assert_array_equal(batch.terminated, k.astype(int) % 3 == 0)


# ---------------------------------------------------------------- ring order


def test_wrap_around_one_at_a_time_keeps_the_newest():
    buf = ReplayBuffer(10, SHAPE)
    for k in range(13):
        buf.push(*transition(k))
    # 13 pushes into 10 slots: 10, 11, 12 overwrote 0, 1, 2 in slots 0, 1, 2
    assert len(buf) == 10 and buf.pos == 3
    np.testing.assert_array_equal(buf.reward, [10, 11, 12, 3, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(buf.obs[:, 0, 0], [10, 11, 12, 3, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(buf.next_obs[:, 4, 4], np.array([10, 11, 12, 3, 4, 5, 6, 7, 8, 9]) + 0.5)


def test_wrap_around_with_four_agent_batches():
    buf = ReplayBuffer(10, SHAPE)
    for step in range(4):  # 4 env steps × 4 agents = transitions 0..15
        buf.push(*transitions(range(4 * step, 4 * step + 4)))
    # the newest 10 are 6..15, transition k sits in slot k mod 10
    assert len(buf) == 10 and buf.pos == 6
    np.testing.assert_array_equal(buf.reward, [10, 11, 12, 13, 14, 15, 6, 7, 8, 9])
    np.testing.assert_array_equal(buf.action, np.array([10, 11, 12, 13, 14, 15, 6, 7, 8, 9]) % 5)


def test_batch_larger_than_capacity_keeps_its_newest():
    buf = ReplayBuffer(10, SHAPE)
    buf.push(*transitions(range(3)))
    buf.push(*transitions(range(3, 26)))  # 23 at once into 10 slots
    # 26 transitions in all: the newest 10 are 16..25, k in slot k mod 10, next write at 26 mod 10
    assert len(buf) == 10 and buf.pos == 6
    np.testing.assert_array_equal(buf.reward, [20, 21, 22, 23, 24, 25, 16, 17, 18, 19])
    np.testing.assert_array_equal(buf.obs[:, 2, 3], [20, 21, 22, 23, 24, 25, 16, 17, 18, 19])


def test_partial_fill_uses_the_first_slots():
    buf = ReplayBuffer(8, SHAPE)
    buf.push(*transitions(range(5)))
    assert len(buf) == 5 and buf.pos == 5
    np.testing.assert_array_equal(buf.reward[:5], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(buf.reward[5:], [0, 0, 0])  # untouched zeros


# ---------------------------------------------------------------- sampling


def test_samples_come_only_from_filled_slots_and_rows_stay_together():
    buf = ReplayBuffer(1000, SHAPE, seed=1)
    buf.push(*transitions(range(100, 137)))  # 37 markers 100..136 in a buffer of 1000
    seen = set()
    for _ in range(200):
        batch = buf.sample(37)
        assert set(batch.reward.tolist()) <= set(range(100, 137))
        assert_rows_consistent(batch)
        seen |= set(batch.reward.tolist())
    assert seen == set(range(100, 137))  # every filled slot is reachable


def test_samples_after_wrap_are_the_newest_only():
    buf = ReplayBuffer(10, SHAPE, seed=2)
    buf.push(*transitions(range(26)))
    rewards = np.concatenate([buf.sample(10).reward for _ in range(100)])
    assert set(rewards.tolist()) == set(range(16, 26))


def test_sampled_indices_are_uniform_chi_square():
    n, draws = 50, 20_000
    buf = filled(n, seed=3)
    counts = np.bincount(np.concatenate([buf.sample(50).reward.astype(int) for _ in range(draws // 50)]),
                         minlength=n)
    expected = draws / n
    chi2 = ((counts - expected) ** 2 / expected).sum()
    # chi-square with n - 1 = 49 degrees of freedom: 0.1% and 99.9% quantiles 23.98 and 85.35 (tables);
    # above: some slots favoured (e.g. only half the buffer sampled); below: too even to be iid draws
    assert 23.98 < chi2 < 85.35, chi2


def test_sampling_is_with_replacement():
    buf = filled(50, seed=4)
    # 50 iid draws from 50 slots are all distinct with probability 50!/50^50 ~ 3e-21
    assert len(set(buf.sample(50).reward.tolist())) < 50


def test_same_seed_same_samples_and_matches_a_fresh_generator():
    a, b = filled(40, seed=7), filled(40, seed=7)
    oracle = np.random.default_rng(7)
    for _ in range(5):
        sa, sb = a.sample(16), b.sample(16)
        for x, y in zip(sa, sb):
            np.testing.assert_array_equal(x, y)
        # slot i holds marker i: the rewards are the indices drawn by integers(0, len, batch)
        np.testing.assert_array_equal(sa.reward, oracle.integers(0, 40, size=16))


def test_different_seeds_differ():
    a, b = filled(40, seed=7), filled(40, seed=8)
    assert not np.array_equal(a.sample(32).reward, b.sample(32).reward)
    c, d = filled(40, seed=None), filled(40, seed=None)
    assert not np.array_equal(c.sample(32).reward, d.sample(32).reward)


def test_batch_dtypes_and_shapes_and_tensors():
    batch = filled(20).sample(8)
    assert isinstance(batch, Batch)
    assert batch.obs.shape == (8, 5, 5) and batch.obs.dtype == np.float32
    assert batch.next_obs.shape == (8, 5, 5) and batch.next_obs.dtype == np.float32
    assert batch.action.shape == (8,) and batch.action.dtype == np.int64
    assert batch.reward.shape == (8,) and batch.reward.dtype == np.float32
    assert batch.terminated.shape == (8,) and batch.terminated.dtype == np.bool_
    t = batch.as_tensors()
    assert (t.obs.dtype, t.action.dtype, t.reward.dtype, t.next_obs.dtype, t.terminated.dtype) == \
        (torch.float32, torch.int64, torch.float32, torch.float32, torch.float32)
    assert t.obs.shape == (8, 5, 5) and t.terminated.shape == (8,)
    # terminated is 0/1: transition k is terminal iff k mod 3 == 0
    expected = torch.tensor([float(int(k) % 3 == 0) for k in batch.reward])
    torch.testing.assert_close(t.terminated, expected)
    torch.testing.assert_close(t.action, torch.tensor(batch.reward.astype(int) % 5))


def test_sample_returns_copies():
    buf = filled(10)
    batch = buf.sample(10)
    batch.reward[:] = -1
    batch.obs[:] = -1
    assert (buf.reward >= 0).all() and (buf.obs >= 0).all()


# ---------------------------------------------------------------- resume


def test_state_dict_round_trip_gives_the_same_future():
    a = ReplayBuffer(16, SHAPE, seed=3)
    a.push(*transitions(range(30)))  # wrapped
    a.sample(8), a.sample(8)        # advance the RNG
    state = pickle.loads(pickle.dumps(a.state_dict()))  # as torch.save / a checkpoint file would
    b = ReplayBuffer(16, SHAPE, seed=999)
    b.load_state_dict(state)
    assert (len(b), b.pos) == (len(a), a.pos) == (16, 14)
    for step in range(3):
        more = transitions(range(100 + 4 * step, 104 + 4 * step))
        a.push(*more), b.push(*more)
        for x, y in zip(a.sample(12), b.sample(12)):
            np.testing.assert_array_equal(x, y)


def test_state_dict_is_a_snapshot():
    a = filled(10, capacity=12, seed=0)
    state = a.state_dict()
    rng_before = a.rng.bit_generator.state
    a.push(*transition(99)), a.sample(4)
    assert state["size"] == 10 and state["pos"] == 10 and 99 not in state["reward"]
    assert not state["obs"][10].any() and not state["next_obs"][10].any()  # slot 10 was empty at the snapshot
    assert state["rng_state"] == rng_before


@pytest.mark.parametrize("change, message", [
    (lambda s: s.update(capacity=20), "capacity"),
    (lambda s: s.update(obs_shape=(4, 5)), "obs_shape"),
    (lambda s: s.update(obs=np.zeros((16, 4, 5), np.float32)), "obs"),
    (lambda s: s.update(action=s["action"].astype(np.int32)), "action"),
    (lambda s: s.update(terminated=list(s["terminated"])), "terminated"),
    (lambda s: s.update(size=17), "size"),
    (lambda s: s.update(pos=16), "pos"),
    (lambda s: s.update(pos=3, size=5), "inconsistent"),
    (lambda s: s.pop("rng_state"), "missing"),
    (lambda s: s.update(rng_state=np.random.MT19937(0).state), "rng_state"),  # another bit generator
    (lambda s: s.update(rng_state="not a state"), "rng_state"),
])
def test_load_state_dict_rejects_mismatch(change, message):
    state = filled(5, capacity=16).state_dict()
    change(state)
    buf = ReplayBuffer(16, SHAPE, seed=0)
    before = buf.state_dict()
    with pytest.raises(ValueError, match=message):
        buf.load_state_dict(state)
    # nothing was loaded
    assert len(buf) == 0 and buf.rng.bit_generator.state == before["rng_state"]


# ---------------------------------------------------------------- memory


def test_nbytes_is_capacity_times_213_bytes():
    buf = ReplayBuffer(DEFAULTS.capacity, DEFAULTS.obs_shape)
    # obs + next_obs: 2 × 25 float32 = 200; action int64 8; reward float32 4; terminated bool 1 → 213 bytes
    per_transition = 2 * 25 * 4 + 8 + 4 + 1
    assert per_transition == 213
    arrays = (buf.obs.nbytes + buf.action.nbytes + buf.reward.nbytes + buf.next_obs.nbytes
              + buf.terminated.nbytes)
    assert arrays == buf.nbytes == 213 * 100_000 == 21_300_000


def test_memory_allocated_is_nothing_more_than_the_arrays():
    capacity = 20_000
    batch = transitions(range(capacity + 7))  # built before tracing: only the buffer's own memory counts
    tracemalloc.start()  # numpy reports its array memory to tracemalloc
    try:
        before = tracemalloc.get_traced_memory()[0]
        buf = ReplayBuffer(capacity, SHAPE, seed=0)
        buf.push(*batch)
        buf.sample(1000)
        allocated = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    # the five arrays (213 bytes × capacity) plus a few kB of objects; push and sample temporaries are freed
    assert 213 * capacity <= allocated < 213 * capacity + 20_000, allocated


# ---------------------------------------------------------------- bad input


def good():
    return list(transition(1))


@pytest.mark.parametrize("index, value, error, message", [
    (0, np.zeros((5, 4)), ValueError, r"\(5, 5\)"),                     # obs shape
    (0, np.zeros((4, 5, 4)), ValueError, r"\(5, 5\)"),                  # batch obs shape
    (3, np.zeros((4, 5)), ValueError, r"next_obs must have shape \(5, 5\)"),
    (1, np.array([1]), ValueError, "action must have shape"),           # batched action with single obs
    (1, 1.0, TypeError, "action must be integers"),
    (1, -1, ValueError, "action must lie in"),
    (1, np.uint64(2 ** 63), ValueError, "action must lie in"),          # does not fit int64
    (1, 2 ** 70, TypeError, "action must be integers"),                 # Python int beyond int64
    (1, True, TypeError, "action must be integers"),
    (2, float("nan"), ValueError, "reward must be finite"),
    (2, float("inf"), ValueError, "reward must be finite"),
    (2, 1e39, ValueError, "reward must be finite"),                     # overflows float32
    (2, "1.0", TypeError, "reward must hold real numbers"),
    (0, np.full((5, 5), np.nan), ValueError, "obs must be finite"),
    (4, 2, TypeError, "terminated must be bool"),
    (4, 0.5, TypeError, "terminated must be bool"),
])
def test_bad_single_push_raises_and_changes_nothing(index, value, error, message):
    buf = ReplayBuffer(4, SHAPE)
    args = good()
    args[index] = value
    with pytest.raises(error, match=message):
        buf.push(*args)
    assert len(buf) == 0 and buf.pos == 0 and not buf.obs.any()


def test_batch_lengths_must_match():
    obs, action, reward, next_obs, terminated = transitions(range(4))
    buf = ReplayBuffer(8, SHAPE)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        buf.push(obs, action[:3], reward, next_obs, terminated)
    with pytest.raises(ValueError, match=r"next_obs must have shape \(4, 5, 5\)"):
        buf.push(obs, action, reward, next_obs[:3], terminated)
    with pytest.raises(ValueError, match="empty batch"):
        buf.push(obs[:0], action[:0], reward[:0], next_obs[:0], terminated[:0])
    assert len(buf) == 0


def test_n_actions_bounds_actions_and_accepts_integer_types():
    buf = ReplayBuffer(8, SHAPE, n_actions=5)
    with pytest.raises(ValueError, match=r"\[0, 4\]"):
        buf.push(*transitions(range(4))[:1], np.array([0, 1, 5, 2]), *transitions(range(4))[2:])
    obs, _, reward, next_obs, _ = transitions(range(4))
    # int32 actions, a torch tensor, 0/1 integer terminated: all stored as int64 / bool
    buf.push(obs, torch.tensor([4, 3, 2, 1], dtype=torch.int32), reward, next_obs, np.array([0, 1, 0, 1]))
    np.testing.assert_array_equal(buf.action[:4], [4, 3, 2, 1])
    np.testing.assert_array_equal(buf.terminated[:4], [False, True, False, True])
    assert buf.action.dtype == np.int64


@pytest.mark.parametrize("capacity, error", [(0, ValueError), (-5, ValueError), (2.5, TypeError),
                                             (True, TypeError), ("10", TypeError)])
def test_bad_capacity_raises(capacity, error):
    with pytest.raises(error, match="capacity"):
        ReplayBuffer(capacity, SHAPE)


@pytest.mark.parametrize("obs_shape", [(0, 5), (5, -1), (5.0, 5), "ab"])
def test_bad_obs_shape_raises(obs_shape):
    with pytest.raises(ValueError, match="obs_shape"):
        ReplayBuffer(10, obs_shape)


def test_sampling_errors():
    buf = ReplayBuffer(10, SHAPE, seed=0)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    buf.push(*transitions(range(3)))
    with pytest.raises(ValueError, match="batch_size=4 is more than the 3 transitions stored"):
        buf.sample(4)
    with pytest.raises(ValueError, match="batch_size"):
        buf.sample(0)
    with pytest.raises(TypeError, match="batch_size"):
        buf.sample(2.0)
    assert len(buf.sample(3).reward) == 3
