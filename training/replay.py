"""Replay buffer (observations as uint8) and n-step return accumulation.

The arrays live in memory-mapped files inside the run directory, so a checkpoint
only needs to record how far they are filled: resuming a killed run keeps every
transition it had stored, without rewriting gigabytes at each checkpoint.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import torch

# In the order NStepAccumulator emits a transition, which is the order add() takes.
FIELDS = ("obs", "action", "reward", "next_obs", "not_done", "discount")


class ReplayBuffer:
    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        directory: Path | None = None,
        obs_dtype=np.uint8,
        fields: tuple[str, ...] = FIELDS,
    ):
        """``fields``: a subset of FIELDS, in that order (expert labels keep obs + action)."""
        self.capacity = int(capacity)
        self.fields = tuple(fields)
        self.size = 0
        self.ptr = 0
        shapes = {
            "obs": obs_shape,
            "next_obs": obs_shape,
            "action": (2,),
            "reward": (),
            "not_done": (),
            "discount": (),
        }
        dtypes = {"obs": obs_dtype, "next_obs": obs_dtype}
        self.arrays: dict[str, np.ndarray] = {}
        for name in self.fields:
            shape = (self.capacity, *shapes[name])
            dtype = dtypes.get(name, np.float32)
            if directory is None:
                self.arrays[name] = np.zeros(shape, dtype)
            else:
                directory.mkdir(parents=True, exist_ok=True)
                path = directory / f"{name}.npy"
                mode = "r+" if path.exists() else "w+"
                self.arrays[name] = np.lib.format.open_memmap(path, mode, dtype, shape)

    def __len__(self) -> int:
        return self.size

    def add(self, *values) -> None:
        """One transition: the values of this buffer's ``fields``, in that order."""
        i = self.ptr
        names = self.fields
        if len(values) != len(names):
            wanted = ", ".join(names)
            raise ValueError(f"expected {len(names)} values ({wanted}), got {len(values)}")
        for name, value in zip(names, values, strict=True):
            self.arrays[name][i] = value
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device | str = "cpu"
    ) -> dict[str, torch.Tensor]:
        idx = np.sort(rng.integers(0, self.size, batch_size))  # sorted: friendlier to mmap
        return {
            k: torch.as_tensor(np.ascontiguousarray(v[idx]), device=device)
            for k, v in self.arrays.items()
        }

    def flush(self) -> None:
        for v in self.arrays.values():
            if isinstance(v, np.memmap):
                v.flush()

    def state(self) -> dict:
        self.flush()
        return {"size": self.size, "ptr": self.ptr}

    def restore(self, state: dict) -> None:
        self.size, self.ptr = int(state["size"]), int(state["ptr"])


class NStepAccumulator:
    """Turns one environment's transitions into n-step ones.

    Emits (obs_t, a_t, sum_i gamma^i r_{t+i}, obs_{t+k}, not_done, gamma^k), k <= n.
    A terminal state (collision, goal, lost sight) stops bootstrapping; a time-out
    does not (the episode was cut, the state is not terminal).
    """

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = int(n), float(gamma)
        self.pending: deque = deque()

    def push(self, obs, action, reward, next_obs, terminated: bool, truncated: bool) -> list:
        self.pending.append((obs, action, float(reward)))
        out = []
        if len(self.pending) >= self.n:
            out.append(self._emit(next_obs, terminated))
            self.pending.popleft()
        if terminated or truncated:
            while self.pending:
                out.append(self._emit(next_obs, terminated))
                self.pending.popleft()
        return out

    def _emit(self, next_obs, terminated: bool):
        ret = 0.0
        for i, (_, _, r) in enumerate(self.pending):
            ret += (self.gamma**i) * r
        obs, action, _ = self.pending[0]
        k = len(self.pending)
        return (obs, action, ret, next_obs, 0.0 if terminated else 1.0, self.gamma**k)

    def clear(self) -> None:
        self.pending.clear()
