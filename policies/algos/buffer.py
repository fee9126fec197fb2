"""Replay buffer: a ring of transitions ``(s, a, r, s', terminated)`` in float32 numpy, with
the joint offset each was drawn with where the FK environment randomises the arm
(``arrival_noise``; zeros otherwise)."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt
import torch


class ReplayBuffer:
    """Fixed-capacity ring buffer. ``add`` takes batches ``(B, ...)``; ``sample`` returns torch
    tensors. ``terminated`` marks transitions whose next state completed the task; the others
    are the "unfinished tasks" FK planning starts from."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.act = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rew = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.term = np.zeros(capacity, dtype=np.float32)
        self.offset = np.zeros((capacity, act_dim), dtype=np.float32)
        self.pos = 0
        self.size = 0

    def add(self, obs: npt.ArrayLike, act: npt.ArrayLike, rew: npt.ArrayLike,
            next_obs: npt.ArrayLike, term: npt.ArrayLike, offset: npt.ArrayLike | None = None
            ) -> None:
        """Add a batch; ``offset`` ``(B, n)`` rad: how far each transition's joints settled
        short of the command in a randomised FK environment (``None``: not randomised)."""
        o = np.asarray(obs, dtype=np.float32)
        idx = (self.pos + np.arange(o.shape[0])) % self.capacity
        self.offset[idx] = 0.0 if offset is None else np.asarray(offset, dtype=np.float32)
        self.obs[idx] = o
        self.act[idx] = np.asarray(act, dtype=np.float32)
        self.rew[idx] = np.asarray(rew, dtype=np.float32)
        self.next_obs[idx] = np.asarray(next_obs, dtype=np.float32)
        self.term[idx] = np.asarray(term, dtype=np.float32)
        self.pos = int((self.pos + o.shape[0]) % self.capacity)
        self.size = int(min(self.size + o.shape[0], self.capacity))

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, size=batch)
        return {
            "obs": torch.from_numpy(self.obs[idx]), "act": torch.from_numpy(self.act[idx]),
            "rew": torch.from_numpy(self.rew[idx]), "next_obs": torch.from_numpy(self.next_obs[idx]),
            "term": torch.from_numpy(self.term[idx]), "offset": torch.from_numpy(self.offset[idx]),
        }

    def sample_unfinished(self, count: int, rng: np.random.Generator
                          ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``(s_n, a_n)`` of ``count`` random transitions that did not complete the task."""
        open_idx = np.flatnonzero(self.term[:self.size] == 0.0)
        if open_idx.size == 0:
            open_idx = np.arange(self.size)
        idx = rng.choice(open_idx, size=count)
        return self.obs[idx], self.act[idx]

    def save(self, path: Path | BinaryIO, generation: int | None = None) -> None:
        """Write the filled part (``size`` rows, the ring's own order, with ``pos``) as numpy
        arrays, no pickle; ``generation``: the checkpoint this buffer belongs to."""
        n = self.size
        arrays: dict[str, npt.NDArray[np.generic]] = {
            "obs": self.obs[:n], "act": self.act[:n], "rew": self.rew[:n],
            "next_obs": self.next_obs[:n], "term": self.term[:n], "offset": self.offset[:n],
            "pos": np.array(self.pos)}
        if generation is not None:
            arrays["generation"] = np.array(generation)
        np.savez(path, **arrays)  # type: ignore[arg-type]  # numpy's stub types allow_pickle

    @staticmethod
    def generation(path: Path) -> int | None:
        """The checkpoint generation a saved buffer belongs to (``None``: saved without one,
        by an earlier fkdrl)."""
        with np.load(path, allow_pickle=False) as data:
            return int(data["generation"]) if "generation" in data.files else None

    def load(self, path: Path) -> None:
        with np.load(path, allow_pickle=False) as data:
            n = data["obs"].shape[0]
            if n > self.capacity:
                raise ValueError(f"{path}: {n:,} transitions, more than the capacity "
                                 f"{self.capacity:,}")
            for name in ("obs", "act", "rew", "next_obs", "term"):
                getattr(self, name)[:n] = data[name]
            # Buffers saved before the offsets were kept come from unrandomised runs.
            self.offset[:n] = data["offset"] if "offset" in data.files else 0.0
            self.size = n
            self.pos = int(data["pos"])
