"""Step 4: the experience replay buffer of (NoisyNet-)MADQN (paper Alg. 1 lines 1, 9-10 and Eq. 8).

Alg. 1 stores every agent's transition (s_t, a_t, r_t, s_{t+1}) in a replay memory D of capacity N (line 9)
and learns from a minibatch of N_T transitions drawn from it (line 10): the inner expectation of the loss
(Eq. 8 of the compiled paper, LaTeX label eq_2.7; docs/paper.md §6) is over (s, a, r, s') ~ D.
Consecutive transitions of a platoon are strongly correlated (nearly the same speeds one step later, four
agents in nearly the same state); minibatches drawn uniformly from a large memory are not.

The buffer is a preallocated numpy ring: slot `pos` is written next, slots 0 .. len-1 are the filled ones, and
once `capacity` transitions are stored each new one overwrites the oldest. Memory is capacity × one transition
and nothing more; for an observation of V × 5 float32 (V = 5 vehicles):

    obs, next_obs (2 × 25 float32) + action (int64) + reward (float32) + terminated (bool)
        = 2 × 100 + 8 + 4 + 1 = 213 bytes,

so the default capacity of 100,000 transitions (25,000 env steps × 4 agents) takes 21,300,000 bytes = 21.3 MB
(`nbytes`). A 200-episode run of at most 100 steps (docs/paper.md §6) makes at most 80,000 transitions: with the
default capacity it never wraps, the buffer keeps the whole run.

Decisions (docs/paper.md §6; the paper gives no buffer size or sampling scheme):
- One buffer shared by all agents instead of Alg. 1's D_1, ..., D_n: with one shared network, per-agent
  buffers sampled alike are equivalent. Each env step pushes the n agents' transitions as one batch.
- Uniform sampling with replacement, as CleanRL and Stable-Baselines3: the indices j_1, ..., j_B are iid
  uniform over the filled slots, `rng.integers(0, len(self), batch_size)` from the buffer's own numpy
  Generator (seeded by `seed`, no global random state).
- Sampling more transitions than are stored raises ValueError (with replacement could allow it, but a learner
  that asks for 128 from 10 has forgotten its warm-up), as does sampling from an empty buffer.
- `terminated` is stored, not `done`: a time-limit truncation is not terminal, the learner bootstraps
  through it.
- A batch push larger than the capacity keeps its newest `capacity` transitions, exactly what pushing them one
  at a time would leave.
- Inputs are checked before anything is written: shapes, integer actions ≥ 0 (and < n_actions when given),
  finite obs and rewards, bool (or 0/1) terminated; a bad push raises and leaves the buffer unchanged.
- `state_dict()` holds copies of the arrays, the write position, the size and the Generator's
  `bit_generator.state`: a buffer loaded from it samples exactly what the uninterrupted buffer would.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch


@dataclass(frozen=True)
class ReplayDefaults:
    """Constants of the replay buffer (the paper gives none: docs/paper.md §6)."""

    capacity: int = 100_000
    """Transitions kept: 25,000 env steps × 4 agents; 213 bytes each, 21.3 MB in all."""
    obs_shape: tuple[int, ...] = (5, 5)
    """One agent's observation: V = 5 vehicles × (presence, x, y, vx, vy) (paper §2.1.2)."""
    n_actions: int = 5
    """Meta-actions LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER (paper §2.1.1)."""


DEFAULTS = ReplayDefaults()

_INT64_MAX = np.iinfo(np.int64).max


class Batch(NamedTuple):
    """A minibatch of B transitions: numpy arrays from `ReplayBuffer.sample`, tensors from `as_tensors`."""

    obs: np.ndarray         # (B, *obs_shape) float32   s_j
    action: np.ndarray      # (B,) int64                a_j
    reward: np.ndarray      # (B,) float32              r_j
    next_obs: np.ndarray    # (B, *obs_shape) float32   s_{j+1}
    terminated: np.ndarray  # (B,) bool                 s_{j+1} terminal (float32 0/1 as a tensor)

    def as_tensors(self, device: str | torch.device = "cpu") -> Batch:
        """The same batch as torch tensors on `device`, ready for the loss: terminated becomes float32 0/1."""
        return Batch(
            obs=torch.as_tensor(self.obs, dtype=torch.float32, device=device),
            action=torch.as_tensor(self.action, dtype=torch.int64, device=device),
            reward=torch.as_tensor(self.reward, dtype=torch.float32, device=device),
            next_obs=torch.as_tensor(self.next_obs, dtype=torch.float32, device=device),
            terminated=torch.as_tensor(self.terminated, dtype=torch.float32, device=device),
        )


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return int(value)


class ReplayBuffer:
    """Ring buffer of (obs, action, reward, next_obs, terminated) transitions, sampled uniformly.

    capacity: transitions kept (> 0). obs_shape: one observation's shape, e.g. (V, 5). seed: of the buffer's
    own numpy Generator (None: fresh entropy). n_actions: when given, actions must lie in [0, n_actions).
    """

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], seed: int | None = None,
                 n_actions: int | None = None):
        self.capacity = _check_int("capacity", capacity, 1)
        if isinstance(obs_shape, (int, np.integer)):
            obs_shape = (obs_shape,)
        try:
            self.obs_shape = tuple(_check_int("obs_shape entry", d, 1) for d in obs_shape)
        except (TypeError, ValueError) as err:
            raise ValueError(f"obs_shape must be a tuple of positive ints such as (5, 5), "
                             f"got {obs_shape!r}") from err
        self.n_actions = None if n_actions is None else _check_int("n_actions", n_actions, 1)
        self.rng = np.random.default_rng(seed)
        c = self.capacity
        self.obs = np.zeros((c, *self.obs_shape), dtype=np.float32)       # (C, *obs_shape)
        self.action = np.zeros(c, dtype=np.int64)                          # (C,)
        self.reward = np.zeros(c, dtype=np.float32)                        # (C,)
        self.next_obs = np.zeros((c, *self.obs_shape), dtype=np.float32)  # (C, *obs_shape)
        self.terminated = np.zeros(c, dtype=bool)                          # (C,)
        self.pos = 0   # slot written next
        self.size = 0  # filled slots: 0 .. size-1

    def __len__(self) -> int:
        return self.size

    def __repr__(self) -> str:
        return (f"ReplayBuffer(capacity={self.capacity}, obs_shape={self.obs_shape}, len={self.size}, "
                f"pos={self.pos}, nbytes={self.nbytes:,})")

    @property
    def nbytes(self) -> int:
        """Bytes held by the five arrays: capacity × (2 obs + int64 + float32 + bool)."""
        return sum(a.nbytes for a in (self.obs, self.action, self.reward, self.next_obs, self.terminated))

    def _check(self, obs, action, reward, next_obs, terminated):
        """The five inputs as arrays with a leading batch axis of length B, or an error saying what is bad."""
        obs, next_obs = np.asarray(obs), np.asarray(next_obs)
        action, reward, terminated = np.asarray(action), np.asarray(reward), np.asarray(terminated)
        shape = self.obs_shape
        if obs.shape == shape:                                   # one transition: scalars for the rest
            batch, lead = 1, ()
        elif obs.ndim == len(shape) + 1 and obs.shape[1:] == shape:
            batch, lead = obs.shape[0], (obs.shape[0],)
        else:
            batched = "(B, " + ", ".join(map(str, shape)) + ")"
            raise ValueError(f"obs must have shape {shape} (one transition) or {batched} (a batch of B), "
                             f"got {obs.shape}")
        if batch == 0:
            raise ValueError("cannot push an empty batch (B = 0)")
        for name, arr, want in (("next_obs", next_obs, lead + shape), ("action", action, lead),
                                ("reward", reward, lead), ("terminated", terminated, lead)):
            if arr.shape != want:
                raise ValueError(f"{name} must have shape {want} to match obs of shape {obs.shape}, "
                                 f"got {arr.shape}")
        for name, arr in (("obs", obs), ("next_obs", next_obs), ("reward", reward)):
            if arr.dtype.kind not in "fiu":
                raise TypeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
        with np.errstate(over="ignore"):  # a value beyond float32 becomes inf, refused just below
            obs, next_obs = obs.astype(np.float32), next_obs.astype(np.float32)
            reward = reward.astype(np.float32)
        for name, arr in (("obs", obs), ("next_obs", next_obs), ("reward", reward)):
            if not np.isfinite(arr).all():
                bad = np.count_nonzero(~np.isfinite(arr))
                raise ValueError(f"{name} must be finite (in float32), got {bad} NaN/inf value(s)")
        if action.dtype.kind not in "iu":
            raise TypeError(f"action must be integers (indices of actions), got dtype {action.dtype}")
        high = _INT64_MAX if self.n_actions is None else self.n_actions - 1
        if (action < 0).any() or (action > high).any():
            raise ValueError(f"action must lie in [0, {high}], got {action}")
        if terminated.dtype.kind in "iu" and np.isin(terminated, (0, 1)).all():
            terminated = terminated.astype(bool)
        elif terminated.dtype.kind != "b":
            raise TypeError(f"terminated must be bool (or 0/1 integers), got {terminated} of dtype "
                            f"{terminated.dtype}")
        # leading batch axis of length B on all five
        return (obs.reshape(batch, *shape), action.astype(np.int64).reshape(batch), reward.reshape(batch),
                next_obs.reshape(batch, *shape), terminated.reshape(batch))

    def push(self, obs, action, reward, next_obs, terminated) -> None:
        """Store one transition (obs of shape obs_shape, the rest scalars) or a batch of B (obs of shape
        (B, *obs_shape), the rest of shape (B,)), e.g. the 4 agents' transitions of one env step."""
        obs, action, reward, next_obs, terminated = self._check(obs, action, reward, next_obs, terminated)
        batch = len(action)
        if batch > self.capacity:  # only the newest `capacity` would survive one-at-a-time pushes
            skip = batch - self.capacity
            self.pos = (self.pos + skip) % self.capacity
            obs, action, reward, next_obs, terminated = (
                a[skip:] for a in (obs, action, reward, next_obs, terminated))
            batch = self.capacity
        # transition k of the batch goes to slot (pos + k) mod capacity
        slots = (self.pos + np.arange(batch)) % self.capacity  # (B,)
        self.obs[slots] = obs
        self.action[slots] = action
        self.reward[slots] = reward
        self.next_obs[slots] = next_obs
        self.terminated[slots] = terminated
        self.pos = (self.pos + batch) % self.capacity
        self.size = min(self.size + batch, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """batch_size transitions drawn uniformly with replacement from the filled slots (numpy arrays)."""
        batch_size = _check_int("batch_size", batch_size, 1)
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer: push transitions first")
        if batch_size > self.size:
            raise ValueError(f"batch_size={batch_size} is more than the {self.size} transitions stored: "
                             f"push at least {batch_size} before sampling")
        # j_1, ..., j_B iid ~ U{0, ..., |D| - 1}
        idx = self.rng.integers(0, self.size, size=batch_size)  # (B,)
        return Batch(self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx],
                     self.terminated[idx])

    def state_dict(self) -> dict:
        """A snapshot (copies) of the arrays, pos, size and RNG state, for `load_state_dict` to resume.

        It holds numpy arrays; `platoon.runs.save_checkpoint` stores them as tensors, so that the checkpoint is
        read back with ``torch.load(..., weights_only=True)``.
        """
        return {
            "capacity": self.capacity, "obs_shape": self.obs_shape, "pos": self.pos, "size": self.size,
            "obs": self.obs.copy(), "action": self.action.copy(), "reward": self.reward.copy(),
            "next_obs": self.next_obs.copy(), "terminated": self.terminated.copy(),
            "rng_state": copy.deepcopy(self.rng.bit_generator.state),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict()` of a buffer of the same capacity and obs_shape (all checked first)."""
        keys = ("capacity", "obs_shape", "pos", "size", "obs", "action", "reward", "next_obs", "terminated",
                "rng_state")
        if not isinstance(state, dict):
            raise TypeError(f"state must be the dict of ReplayBuffer.state_dict(), "
                            f"got {type(state).__name__}")
        missing = [k for k in keys if k not in state]
        if missing:
            raise ValueError(f"state is missing {missing}; expected the keys {list(keys)}")
        if state["capacity"] != self.capacity:
            raise ValueError(f"state has capacity {state['capacity']}, "
                             f"this buffer has capacity {self.capacity}")
        if tuple(state["obs_shape"]) != self.obs_shape:
            raise ValueError(f"state has obs_shape {tuple(state['obs_shape'])}, "
                             f"this buffer has obs_shape {self.obs_shape}")
        for name in ("obs", "action", "reward", "next_obs", "terminated"):
            mine, theirs = getattr(self, name), state[name]
            if not isinstance(theirs, np.ndarray) or theirs.shape != mine.shape or theirs.dtype != mine.dtype:
                got = (f"shape {theirs.shape} and dtype {theirs.dtype}" if isinstance(theirs, np.ndarray)
                       else type(theirs).__name__)
                raise ValueError(f"state[{name!r}] must be an array of shape {mine.shape} and dtype "
                                 f"{mine.dtype}, got {got}")
        pos, size = state["pos"], state["size"]
        if not (isinstance(size, (int, np.integer)) and 0 <= size <= self.capacity):
            raise ValueError(f"state['size'] must be an int in [0, {self.capacity}], got {size!r}")
        if not (isinstance(pos, (int, np.integer)) and 0 <= pos < self.capacity):
            raise ValueError(f"state['pos'] must be an int in [0, {self.capacity - 1}], got {pos!r}")
        if size < self.capacity and pos != size:
            raise ValueError(f"state is inconsistent: a buffer that is not full writes at pos = size, "
                             f"got pos={pos}, size={size}")
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = copy.deepcopy(state["rng_state"])
        except (TypeError, ValueError, KeyError) as err:
            raise ValueError(f"state['rng_state'] is not a valid {type(rng.bit_generator).__name__} state: "
                             f"{err}") from err
        for name in ("obs", "action", "reward", "next_obs", "terminated"):
            getattr(self, name)[...] = state[name]
        self.pos, self.size, self.rng = int(pos), int(size), rng
