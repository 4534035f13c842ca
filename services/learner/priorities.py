"""MEP's episode prioritization, learner side: score replay episodes with the curriculum's mixture, sample by rank.

MEP (Zhao et al. 2019) replays an episode with a probability that grows with the rank of its trajectory's rarity:
e = -log p(trajectory) under the mixture the curriculum fits (services/curriculum/trajectory_density.py), dense
rank r = 0, 1, ... from the most common trajectory up, and P(episode) proportional to r^(1 / (temperature + 0.01)).
The most common trajectory gets rank 0 and is never replayed until the ranking changes. Time steps inside the
chosen episode are drawn uniformly and relabeled by HER as usual; the transitions keep weight 1 (MEP has no
importance weights and no entropy term in any loss).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
from scipy.stats import rankdata

from dcrl.core.trajectories import GaussianMixtureParameters

# Rows of features scored at once: (rows, D) float64 temporaries per component stay near 5 MB for D = 153.
DEFAULT_CHUNK_ROWS = 4096
# The exponent 1 / (temperature + 0.01) of the authors' code: the 0.01 keeps it finite at temperature 0.
TEMPERATURE_OFFSET = 0.01
MIXTURE_FIELDS = ("weights", "log_offsets", "means", "precisions_cholesky")


class MixtureArrays(Protocol):
    """Anything that carries a mixture's arrays under GaussianMixtureParameters' names (a message, for one)."""

    @property
    def weights(self) -> np.ndarray: ...
    @property
    def log_offsets(self) -> np.ndarray: ...
    @property
    def means(self) -> np.ndarray: ...
    @property
    def precisions_cholesky(self) -> np.ndarray: ...


def _check_features(params: GaussianMixtureParameters, features: np.ndarray) -> np.ndarray:
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[1] != params.dim:
        raise ValueError(f"features must have shape (n, {params.dim}) for this mixture, got {features.shape}")
    if not np.isfinite(features).all():
        raise ValueError("features hold NaN or inf")
    return features


def mixture_log_density(
    params: GaussianMixtureParameters, features: np.ndarray, *, chunk_rows: int = DEFAULT_CHUNK_ROWS
) -> np.ndarray:
    """log p(x) of each row of features (n, D) under the mixture: sklearn's score_samples, in numpy. (n,) float64.

    log p(x) = logsumexp_k [ c_k + log|L_k| - D/2 log(2 pi) - |(x - mu_k) L_k|^2 / 2 ] with c_k = log_offsets_k and
    log|L_k| the sum of the log diagonal of the triangular factor. Rows go `chunk_rows` at a time, so memory stays
    bounded by chunk_rows x D x K float64 whatever n is.
    """
    if chunk_rows < 1:
        raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
    features = _check_features(params, features)
    dim = params.dim
    chol = params.precisions_cholesky
    constant = (
        params.log_offsets
        + np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        - 0.5 * dim * math.log(2.0 * math.pi)
    )
    log_density = np.empty(len(features), dtype=np.float64)
    per_component = np.empty((min(chunk_rows, len(features)), params.n_components), dtype=np.float64)
    for start in range(0, len(features), chunk_rows):
        rows = features[start : start + chunk_rows]
        joint = per_component[: len(rows)]
        for k in range(params.n_components):  # K is 3: a loop over components, each a BLAS product over rows
            whitened = (rows - params.means[k]) @ chol[k]
            joint[:, k] = constant[k] - 0.5 * np.einsum("ij,ij->i", whitened, whitened)
        peak = joint.max(axis=1)
        log_density[start : start + len(rows)] = peak + np.log(np.exp(joint - peak[:, np.newaxis]).sum(axis=1))
    return log_density


def _check_temperature(temperature: float) -> float:
    if not (math.isfinite(temperature) and temperature >= 0):
        raise ValueError(f"temperature must be a finite number >= 0, got {temperature}")
    return float(temperature)


def rank_priorities(log_density: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Sample probability of each episode from its trajectory's log-density (n,): MEP's rank-based priority.

    The authors' code takes e = -log p, e -= min e, clips e at 0, divides by its sum, and ranks: r = dense rank of
    e minus 1, so the most common trajectory (and every trajectory tied with it) has r = 0 and equal values share a
    rank. p = r^(1 / (temperature + 0.01)), normalized to sum 1.

    The shift and the division by a positive sum are strictly increasing maps, and the clip does nothing after
    subtracting the minimum of the same values, so the dense rank of e equals the dense rank of -log p: this
    function ranks -log p directly. That is the same ranking without its two floating-point hazards: e - min e and
    the sum overflow to inf for log-densities spread over more than ~1e308 (then e / sum is NaN), and the shift and
    the division can round distinct values together (log-densities 0, 1 and 1e-305 give e - min e = 1, 0, 1).
    (In the authors' code the minimum and the sum are those of the fit, so an episode inserted after the fit and
    more common than every fitted one is clipped to 0 and ties with rank 0; here the minimum is that of the
    episodes ranked, so only the most common of them gets rank 0.)

    The powers are taken of r / max r, which normalizes to the same probabilities and cannot overflow at small
    temperatures (r^100 for r in the thousands would). When every rank is 0 (all log-densities equal, or a single
    episode) the formula gives 0 / 0; the probabilities are then uniform, the limit of equal priorities.
    """
    log_density = np.asarray(log_density, dtype=np.float64)
    if log_density.ndim != 1 or len(log_density) == 0:
        raise ValueError(f"log-densities must be a non-empty 1-D array, got shape {log_density.shape}")
    if not np.isfinite(log_density).all():
        raise ValueError("log-densities must be finite")
    exponent = 1.0 / (_check_temperature(temperature) + TEMPERATURE_OFFSET)
    rank = rankdata(-log_density, method="dense") - 1.0
    top = rank.max()
    if top == 0:
        return np.full(len(log_density), 1.0 / len(log_density))
    priority = (rank / top) ** exponent
    return priority / priority.sum()


class EpisodePriorities:
    """The learner's MEP state: the latest mixture, one log-density per replay slot, and the sampling distribution.

    Slots are those of the episode replay ring (slot = insertion number mod capacity, slots [0, n_stored) valid).
    Protocol, all on the learner's thread:
    - `set_model(params)` on each new mixture from the curriculum; log-densities of the old mixture are not
      comparable with the new one, so every slot becomes unscored and the learner then calls
      `score(np.arange(n_stored), features of every stored episode)` (about 0.3 s for 20,000 episodes of 153
      numbers on one core).
    - `score([slot], features)` for each episode inserted afterwards (it overwrites the slot's old value).
    - `probabilities(n_stored)` for the episodes of a batch, which the replay's sampler draws from
      (`sampling.draw_indices`). The ranking is recomputed at most once between changes (a few ms for 20,000
      episodes), not on every batch.
    Before the first model every stored episode is equally likely, as in mrl's port; the authors' code instead
    ranks uninitialized memory (np.empty) until its first fit, which is arbitrary.
    """

    def __init__(self, capacity: int, temperature: float = 1.0, *, chunk_rows: int = DEFAULT_CHUNK_ROWS) -> None:
        if capacity < 1:
            raise ValueError(f"EpisodePriorities needs capacity >= 1 (replay episodes), got {capacity}")
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
        self.capacity = capacity
        self.temperature = _check_temperature(temperature)
        self.chunk_rows = chunk_rows
        self._params: GaussianMixtureParameters | None = None
        self._log_density = np.zeros(capacity, dtype=np.float64)
        self._scored = np.zeros(capacity, dtype=bool)
        # The cached distribution over slots [0, _cached_n), and whether a model or score changed since.
        self._dirty = True
        self._cached_n = 0
        self._probability = np.zeros(0)

    @property
    def params(self) -> GaussianMixtureParameters | None:
        return self._params

    @property
    def has_model(self) -> bool:
        return self._params is not None

    def set_model(self, params: GaussianMixtureParameters | MixtureArrays) -> bool:
        """Adopt a new mixture; every slot must then be scored again under it (see the class docstring). True when
        it is new; False (nothing changes, nothing to score again) when it equals the mixture already held, as the
        curriculum's every message repeats it until the next fit.

        Any value with the four arrays will do (such as a wire message holding them in float32); it is checked and
        converted to float64 `GaussianMixtureParameters` once here, not at every score.
        """
        if not isinstance(params, GaussianMixtureParameters):
            missing = [name for name in MIXTURE_FIELDS if not hasattr(params, name)]
            if missing:
                raise ValueError(
                    f"set_model needs a mixture with {', '.join(MIXTURE_FIELDS)}; "
                    f"{type(params).__name__} lacks {', '.join(missing)}"
                )
            params = GaussianMixtureParameters(**{name: getattr(params, name) for name in MIXTURE_FIELDS})
        held = self._params
        if held is not None and all(
            np.array_equal(getattr(held, name), getattr(params, name)) for name in MIXTURE_FIELDS
        ):
            return False
        self._params = params
        self._scored[:] = False
        self._dirty = True
        return True

    def score(self, slot_indices: np.ndarray, features: np.ndarray) -> None:
        """Store the log-density of each slot's trajectory features (n, D) under the current mixture.

        Before the first model there is nothing to score with; the call does nothing (sampling is uniform then).
        """
        slots = np.asarray(slot_indices)
        if slots.ndim != 1 or not (np.issubdtype(slots.dtype, np.integer) or len(slots) == 0):
            raise ValueError(f"slot_indices must be a 1-D integer array, got {slots.dtype} of shape {slots.shape}")
        slots = slots.astype(np.int64)
        if len(slots) and not ((slots >= 0).all() and (slots < self.capacity).all()):
            raise ValueError(f"slot indices must lie in [0, {self.capacity}), got {slots.min()} to {slots.max()}")
        if len(np.unique(slots)) != len(slots):
            raise ValueError("slot indices must be distinct")
        if np.ndim(features) != 2 or len(features) != len(slots):
            raise ValueError(
                f"need one feature row per slot: {len(slots)} slots, features of shape {np.shape(features)}"
            )
        if self._params is None:
            return
        self._log_density[slots] = mixture_log_density(self._params, features, chunk_rows=self.chunk_rows)
        self._scored[slots] = True
        self._dirty = True

    def log_density(self, n_stored: int) -> np.ndarray:
        """A copy of the stored log-densities of slots [0, n_stored) (meaningful where scored)."""
        self._check_n_stored(n_stored)
        return self._log_density[:n_stored].copy()

    def _check_n_stored(self, n_stored: int) -> None:
        if not 1 <= n_stored <= self.capacity:
            raise ValueError(f"n_stored must lie in [1, {self.capacity}], got {n_stored}")

    def probabilities(self, n_stored: int) -> np.ndarray:
        """P(slot) over slots [0, n_stored), read-only; recomputed only after set_model, score or a new n_stored."""
        self._check_n_stored(n_stored)
        if self._dirty or n_stored != self._cached_n:
            self._recompute(n_stored)
        return self._probability

    def _recompute(self, n_stored: int) -> None:
        if self._params is None:
            probability = np.full(n_stored, 1.0 / n_stored)
        else:
            unscored = np.flatnonzero(~self._scored[:n_stored])
            if len(unscored):
                raise ValueError(
                    f"{len(unscored)} of {n_stored} stored slots (first {unscored[0]}) have no log-density under the "
                    "current mixture: after set_model, score every stored episode, then each new one"
                )
            probability = rank_priorities(self._log_density[:n_stored], self.temperature)
        probability.setflags(write=False)
        self._probability = probability
        self._cached_n = n_stored
        self._dirty = False

    def state_dict(self) -> dict[str, Any]:
        """Numpy arrays and plain values; the mixture, when there is one, as its own arrays."""
        return {
            "log_density": self._log_density.copy(),
            "scored": self._scored.copy(),
            "params": None if self._params is None else self._params.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        log_density = np.asarray(state["log_density"], dtype=np.float64)
        scored = np.asarray(state["scored"], dtype=bool)
        if log_density.shape != (self.capacity,) or scored.shape != (self.capacity,):
            raise ValueError(
                f"episode priorities checkpoint holds {log_density.shape[0] if log_density.ndim else 0} slots; this "
                f"replay has {self.capacity}: build it with the checkpoint's replay capacity and task"
            )
        if not np.isfinite(log_density[scored]).all():
            raise ValueError("episode priorities checkpoint holds non-finite log-densities")
        params = None if state["params"] is None else GaussianMixtureParameters.from_state_dict(state["params"])
        self._params = params
        self._log_density[:] = log_density
        self._scored[:] = scored & (params is not None)
        self._dirty = True
