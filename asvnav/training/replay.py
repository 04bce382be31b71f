"""The replay buffer: preallocated numpy arrays, one row per vessel transition.

Parameter sharing (Algorithm 1): every active vessel's transition of every environment
goes into this one buffer. Rows are (obs, action, reward, next_obs, terminal); `terminal`
is set for a collision or the goal, never for the time limit (truncation bootstraps).

Memory: 2 * 39 float32 observations + action (uint8) + reward (float32) + terminal (bool)
= 318 bytes per row, 318 MB at the paper's 1M capacity. `save` writes the filled rows
uncompressed as float32 npz (the same 318 MB when full; writing takes about a second).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from asvnav.paths import atomic_path
from asvnav.sim.layout import OBS_DIM

REPLAY_FORMAT = "asvnav-replay-1"


class ReplayBuffer:
    """A ring buffer of vessel transitions with uniform sampling."""

    def __init__(self, capacity: int, obs_dim: int = OBS_DIM) -> None:
        """Allocate `capacity` rows (the memory is touched lazily by the OS)."""
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros(capacity, dtype=np.uint8)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminal = np.zeros(capacity, dtype=np.bool_)
        self.pos = 0
        """Next row to write."""
        self.size = 0
        """Rows filled (at most capacity)."""

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminal: np.ndarray) -> None:
        """Append n transitions: obs/next_obs [n, 39], action/reward/terminal [n]."""
        n = len(action)
        if n == 0:
            return
        if n > self.capacity:  # only the newest rows survive
            obs, action, reward, next_obs, terminal = (
                a[-self.capacity:] for a in (obs, action, reward, next_obs, terminal))
            n = self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.next_obs[idx] = next_obs
        self.action[idx] = action
        self.reward[idx] = reward
        self.terminal[idx] = terminal
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, rng: np.random.Generator, batch_size: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Uniform sample with replacement: (obs [B,39], action int64 [B], reward [B],
        next_obs [B,39], terminal float32 [B])."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return (self.obs[idx], self.action[idx].astype(np.int64), self.reward[idx],
                self.next_obs[idx], self.terminal[idx].astype(np.float32))

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path, step: int) -> Path:
        """Write the filled rows and the ring position atomically (npz, float32).
        `step` (environment steps) lets a resume check the file matches its checkpoint."""
        path = Path(path)
        n = self.size
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, format=np.array(REPLAY_FORMAT), step=np.int64(step),
                     capacity=np.int64(self.capacity), pos=np.int64(self.pos),
                     size=np.int64(n), obs=self.obs[:n], next_obs=self.next_obs[:n],
                     action=self.action[:n], reward=self.reward[:n],
                     terminal=self.terminal[:n])
        return path

    def load(self, path: str | Path) -> int:
        """Fill the buffer from `save`'s file; returns the step it was saved at.
        Raises ValueError for a corrupt file or a capacity mismatch."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z.files or str(z["format"]) != REPLAY_FORMAT:
                    raise KeyError("not an asvnav replay file")
                cap, n = int(z["capacity"]), int(z["size"])
                if cap != self.capacity:
                    raise ValueError(f"{path}: replay capacity {cap} != {self.capacity}")
                arrays = {k: z[k] for k in ("obs", "next_obs", "action", "reward",
                                            "terminal")}
                pos, step = int(z["pos"]), int(z["step"])
        except (OSError, KeyError, zipfile.BadZipFile, EOFError) as exc:
            raise ValueError(f"{path}: unreadable replay file ({exc})") from None
        except ValueError as exc:
            if "capacity" in str(exc):
                raise
            raise ValueError(f"{path}: unreadable replay file ({exc})") from None
        if any(len(a) != n for a in arrays.values()) or not 0 <= pos < cap:
            raise ValueError(f"{path}: unreadable replay file (inconsistent sizes)")
        for k, a in arrays.items():
            getattr(self, k)[:n] = a
        self.pos, self.size = pos, n
        return step
