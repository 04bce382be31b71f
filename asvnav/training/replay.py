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
import numpy.lib.format as npformat

from asvnav.errors import printable
from asvnav.paths import FileRefused, atomic_path, open_regular_file
from asvnav.sim.layout import N_ACTIONS, OBS_DIM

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

        The file is hostile input: only a regular file of at most `max_file_bytes` is read
        (a FIFO is never opened blocking), each array's header is checked against what this
        buffer holds (dtype, shape, at most `capacity` rows) before it is read, and the
        values must be finite, actions in 0..8. Any failure (a corrupt file, a capacity
        mismatch) is a ValueError, and the buffer is left unchanged."""
        try:
            with open_regular_file(path, self.max_file_bytes()) as fh, \
                    zipfile.ZipFile(fh) as zf:
                arrays, step, pos = self._read_checked(zf, f"{path}")
        except FileRefused as exc:
            raise ValueError(f"{path}: unreadable replay file ({exc})") from None
        except ValueError as exc:
            if str(exc).startswith(f"{path}: "):  # our own message
                raise
            raise ValueError(f"{path}: unreadable replay file "
                             f"({printable(exc, 200)})") from None
        except (OSError, KeyError, zipfile.BadZipFile, EOFError, TypeError, RuntimeError,
                OverflowError, MemoryError, NotImplementedError) as exc:
            raise ValueError(f"{path}: unreadable replay file ({type(exc).__name__}: "
                             f"{printable(exc, 200)})") from None
        n = len(arrays["action"])
        for k, a in arrays.items():
            getattr(self, k)[:n] = a
        self.pos, self.size = pos, n
        return step

    def max_file_bytes(self) -> int:
        """The largest replay file `load` reads: a full buffer plus 1 MiB of zip and npy
        headers."""
        return self.capacity * self.row_bytes() + (1 << 20)

    def row_bytes(self) -> int:
        """Bytes of one row in the file."""
        return 2 * self.obs.shape[1] * 4 + 1 + 4 + 1

    def _read_checked(self, zf: zipfile.ZipFile, where: str
                      ) -> tuple[dict[str, np.ndarray], int, int]:
        """(arrays, step, pos) of a replay zip, every array checked before use."""
        def bad(why: str) -> ValueError:
            return ValueError(f"{where}: unreadable replay file ({why})")

        fmt = _read_member(zf, "format", None, (), where)
        if fmt.dtype.kind != "U" or str(fmt) != REPLAY_FORMAT:
            raise bad("not an asvnav replay file")
        scalars = {k: int(_read_member(zf, k, np.dtype(np.int64), (), where))
                   for k in ("step", "capacity", "pos", "size")}
        cap, n, pos, step = (scalars[k] for k in ("capacity", "size", "pos", "step"))
        if cap != self.capacity:
            raise ValueError(f"{where}: replay capacity {cap} != {self.capacity}")
        if not 0 <= n <= cap or not 0 <= pos < cap or step < 0:
            raise bad("inconsistent sizes")
        d = self.obs.shape[1]
        want = {"obs": (np.float32, (n, d)), "next_obs": (np.float32, (n, d)),
                "action": (np.uint8, (n,)), "reward": (np.float32, (n,)),
                "terminal": (np.bool_, (n,))}
        arrays = {k: _read_member(zf, k, np.dtype(t), shape, where)
                  for k, (t, shape) in want.items()}
        for k in ("obs", "next_obs", "reward"):
            if not np.isfinite(arrays[k]).all():
                raise bad(f"{k} holds NaN or infinite values")
        if n and int(arrays["action"].max()) >= N_ACTIONS:
            raise bad(f"an action is outside 0..{N_ACTIONS - 1}")
        return arrays, step, pos


def _read_member(zf: zipfile.ZipFile, name: str, dtype: np.dtype | None,
                 shape: tuple[int, ...], where: str) -> np.ndarray:
    """The array `name` of an npz, read only if its header has `dtype` (None: any
    non-object dtype) and `shape`; ValueError otherwise (nothing is allocated from an
    unchecked header)."""
    member = name + ".npy"
    if member not in zf.namelist():
        raise ValueError(f"{where}: unreadable replay file (no array {name!r})")
    with zf.open(member) as fh:
        version = npformat.read_magic(fh)
        if version == (1, 0):
            got_shape, _fortran, got = npformat.read_array_header_1_0(fh)
        elif version == (2, 0):
            got_shape, _fortran, got = npformat.read_array_header_2_0(fh)
        else:
            raise ValueError(f"{where}: unreadable replay file ({name}: npy version "
                             f"{version})")
    if got.hasobject or (dtype is not None and got != dtype) or got_shape != shape \
            or (dtype is None and got.itemsize > 4096):
        raise ValueError(f"{where}: unreadable replay file ({name} is "
                         f"{printable(got, 40)} {printable(got_shape, 60)}, expected "
                         f"{dtype if dtype is not None else 'a scalar'} {shape})")
    with zf.open(member) as fh:
        return np.asarray(npformat.read_array(fh, allow_pickle=False))
