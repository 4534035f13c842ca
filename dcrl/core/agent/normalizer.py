"""Running mean/std normalizer for observations and goals, as in openai/baselines HER.

The statistics are running sums of x, x^2 and a count in float64, so they never drift however many updates come
in. The float32 mean and std derived from them are what every consumer uses: the learner's torch batches, the
numpy path and the actors' `Policy` (via `NormalizerStats`) all compute

    clip((clip(x, +-clip_raw) - mean) / std, +-clip)

with the same float32 operands, so one weight file plus one set of statistics is exactly one policy everywhere.
The statistics live on the host; a learner on a GPU keeps a device copy of mean and std for its batches, refreshed
whenever they change (once per episode, never per update).
"""

from __future__ import annotations

import numpy as np
import torch

from dcrl.core.data import NormalizerStats


class RunningNormalizer:
    def __init__(
        self,
        dim: int,
        eps: float = 0.01,
        clip_raw: float = 200.0,
        clip: float = 5.0,
        device: torch.device | str = "cpu",
    ) -> None:
        if dim <= 0:
            raise ValueError(f"normalizer dim = {dim}; it must be the positive size of the vectors it normalizes")
        if not (eps > 0 and clip_raw > 0 and clip > 0):
            raise ValueError(f"normalizer eps, clip_raw and clip must be > 0, got {eps}, {clip_raw}, {clip}")
        self.dim = dim
        self.eps = eps
        self.clip_raw = clip_raw
        self.clip = clip
        self._sum = np.zeros(dim, dtype=np.float64)
        self._sum_of_squares = np.zeros(dim, dtype=np.float64)
        self._count = 0
        # Before any data: mean 0, std 1 (baselines starts the same way), so an untrained policy sees clipped x.
        self._mean = np.zeros(dim, dtype=np.float32)
        self._std = np.ones(dim, dtype=np.float32)
        self.device = torch.device(device)
        # On the CPU the tensors share the arrays' memory and see every change without a copy; on another device
        # they are copies that `_publish` refreshes.
        self._mean_tensor = torch.from_numpy(self._mean).to(self.device)
        self._std_tensor = torch.from_numpy(self._std).to(self.device)

    @property
    def count(self) -> int:
        """How many vectors the statistics were computed from."""
        return self._count

    @property
    def mean(self) -> np.ndarray:
        return self._mean

    @property
    def std(self) -> np.ndarray:
        return self._std

    def update(self, x: np.ndarray) -> None:
        """Add a batch of vectors (n, dim) to the running statistics (after clipping them to +-clip_raw)."""
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"normalizer update needs shape (n, {self.dim}), got {x.shape}")
        clipped = np.clip(x.astype(np.float64, copy=False), -self.clip_raw, self.clip_raw)
        self._sum += clipped.sum(axis=0)
        self._sum_of_squares += np.square(clipped).sum(axis=0)
        self._count += x.shape[0]
        self._recompute()

    def _recompute(self) -> None:
        if self._count == 0:
            return
        mean = self._sum / self._count
        # E[x^2] - E[x]^2 can come out slightly negative from rounding; the eps floor covers that too.
        variance = self._sum_of_squares / self._count - np.square(mean)
        std = np.sqrt(np.maximum(np.square(self.eps), variance))
        # Write in place: on the CPU the torch tensors share this memory, so they see the new statistics.
        self._mean[:] = mean
        self._std[:] = std
        self._publish()

    def _publish(self) -> None:
        """Copy the host statistics to the device tensors (nothing to do on the CPU, where they share memory)."""
        if self.device.type != "cpu":
            self._mean_tensor.copy_(torch.from_numpy(self._mean))
            self._std_tensor.copy_(torch.from_numpy(self._std))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Normalize any array whose last axis is `dim`, in float32 (the precision the networks see)."""
        x = np.asarray(x, dtype=np.float32)
        return _normalize_numpy(x, self._mean, self._std, self.clip_raw, self.clip)

    def normalize_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """The same as `normalize`, for a float32 torch batch (..., dim) on this normalizer's device; a new tensor."""
        clipped = torch.clamp(x, -self.clip_raw, self.clip_raw)
        return torch.clamp_((clipped - self._mean_tensor) / self._std_tensor, -self.clip, self.clip)

    def stats(self) -> NormalizerStats:
        """A float32 copy of mean and std for a `PolicySnapshot`."""
        return NormalizerStats(mean=self._mean.copy(), std=self._std.copy())

    def state_dict(self) -> dict[str, torch.Tensor | int | float]:
        # Tensors, not numpy arrays, so checkpoints load with torch.load(weights_only=True).
        return {
            "sum": torch.from_numpy(self._sum.copy()),
            "sum_of_squares": torch.from_numpy(self._sum_of_squares.copy()),
            "count": self._count,
            "eps": self.eps,
            "clip_raw": self.clip_raw,
            "clip": self.clip,
        }

    def load_state_dict(self, state: dict[str, torch.Tensor | int | float]) -> None:
        sums = state["sum"]
        squares = state["sum_of_squares"]
        assert isinstance(sums, torch.Tensor) and isinstance(squares, torch.Tensor)
        if tuple(sums.shape) != (self.dim,):
            raise ValueError(f"normalizer checkpoint has dim {tuple(sums.shape)}, this normalizer has ({self.dim},)")
        settings = (state["eps"], state["clip_raw"], state["clip"])
        if settings != (self.eps, self.clip_raw, self.clip):
            raise ValueError(
                f"normalizer checkpoint was made with eps, clip_raw, clip = {settings}; this normalizer uses "
                f"{(self.eps, self.clip_raw, self.clip)}: build it with the checkpoint's settings"
            )
        self._sum[:] = sums.numpy()
        self._sum_of_squares[:] = squares.numpy()
        self._count = int(state["count"])
        if self._count == 0:
            self._mean[:] = 0.0
            self._std[:] = 1.0
            self._publish()
        self._recompute()


def _normalize_numpy(
    x: np.ndarray, mean: np.ndarray, std: np.ndarray, clip_raw: float, clip: float, out: np.ndarray | None = None
) -> np.ndarray:
    normalized = np.clip(x, np.float32(-clip_raw), np.float32(clip_raw), out=out)
    np.subtract(normalized, mean, out=normalized)
    np.divide(normalized, std, out=normalized)
    return np.clip(normalized, np.float32(-clip), np.float32(clip), out=normalized)


def normalize_with_stats(
    x: np.ndarray, stats: NormalizerStats, clip_raw: float, clip: float, out: np.ndarray | None = None
) -> np.ndarray:
    """Normalize float32 `x` with published statistics exactly as `RunningNormalizer.normalize` does.

    `out` (float32, x's shape) receives the result without allocating, for callers on a hot path.
    """
    return _normalize_numpy(np.asarray(x, dtype=np.float32), stats.mean, stats.std, clip_raw, clip, out)
