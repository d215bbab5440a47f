"""Sensor noise on the received observation: Gaussian, per feature, sized in physical units.

highway-env's Kinematics observation is noiseless: a vehicle keeping its lane reports the same
lateral position to the last bit from one second to the next. Any check of temporal consistency
(``jaxguard.dynamics``) would be flattered by that, because every perturbation, however small,
breaks a law that real sensors never obey exactly. :class:`SensorNoise` adds what a real sensor
adds: independent Gaussian noise on every feature of every observed vehicle at every step.

Its size is stated in physical units and mapped through the normalisation highway-env applies
(``KinematicObservation.normalize_obs``, highway-env 1.x, with ``features_range`` left at its
default as in the paper's config). Each feature is mapped linearly from a range [lo, hi] onto
[−1, 1], so a physical standard deviation σ becomes 2σ / (hi − lo) in normalised units:

* x: [−5·MAX_SPEED, 5·MAX_SPEED] = [−200, 200] m, so 1 m → 2/400 = 0.005;
* y: [−W·lanes, W·lanes] = [−12, 12] m, so 1 m → 2/24 = 0.0833 (a lane, 4 m, is 0.333);
* vx and vy: [−2·MAX_SPEED, 2·MAX_SPEED] = [−80, 80] m/s, so 0.5 m/s → 1/80 = 0.00625.

(``Vehicle.MAX_SPEED`` = 40 m/s, ``AbstractLane.DEFAULT_WIDTH`` = 4 m; highway-fast has 3 lanes,
and ``len(all_side_lanes)`` is the lane count.) :data:`STATED` is the level the consistency
study reports beside zero noise: 1 m in position and 0.5 m/s in speed, of the order of an
automotive radar's or a camera's error on a vehicle tens of metres away (a few tenths of a metre
to a metre in position; speeds differentiated from those over a second are good to about half a
metre per second). It is large for the lateral position: 1 m is a quarter of a lane, 0.083 in
normalised units, more than the whole ℓ2 budget ε = 0.05 of the paper's attacks, which is the
point of asking whether a consistency check survives it.

Three choices, and why:

* Rows of absent vehicles (all zeros: fewer than 5 vehicles in sight) stay zero: a sensor does not
  report noise where it sees no vehicle, and the zero row is a padding convention the agent and
  the dynamics model's mask both rely on.
* The noisy value is clipped to [−1, 1] as highway-env clips the normalised observation: the
  noise is added to the measurement, and the normalisation (with its clip) comes after it.
* The noise is drawn from one PRNG key per row and step (``jaxguard.attacked_rollouts`` folds
  the step into each slot's key), so a condition's noise is the same whether it runs alone or beside others.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

# the normalisation's ranges are the threat models' (one mapping of world units for both)
from jaxguard.threats import FEATURES, LANE_WIDTH, LANES, MAX_SPEED, feature_ranges  # noqa: F401


def _check_size(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (
            math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class SensorNoise:
    """Gaussian sensor noise of standard deviation ``position_m`` (metres, on x and y) and
    ``speed_ms`` (m/s, on vx and vy), on a road of ``lanes`` lanes (module docstring)."""

    position_m: float
    speed_ms: float
    lanes: int = LANES

    def __post_init__(self):
        _check_size(self.position_m, "position_m")
        _check_size(self.speed_ms, "speed_ms")
        feature_ranges(self.lanes)  # validates lanes

    @property
    def physical_std(self) -> np.ndarray:
        """``(4,)`` the standard deviation of x, y, vx, vy in physical units (m, m, m/s, m/s)."""
        return np.array([self.position_m, self.position_m, self.speed_ms, self.speed_ms])

    @property
    def std(self) -> np.ndarray:
        """``(4,)`` float32: the standard deviation in normalised units, 2σ / (hi − lo)."""
        r = feature_ranges(self.lanes)
        span = np.array([r[f][1] - r[f][0] for f in FEATURES])
        return (2.0 * self.physical_std / span).astype(np.float32)

    @property
    def is_zero(self) -> bool:
        return self.position_m == 0 and self.speed_ms == 0

    def as_dict(self) -> dict:
        """For a results file's meta: the physical sizes and the normalised std they give."""
        return {"position_m": self.position_m, "speed_ms": self.speed_ms, "lanes": self.lanes,
                "std_normalised": [float(s) for s in self.std]}

    def apply(self, obs: jax.Array, keys: jax.Array) -> jax.Array:
        """``obs (N, V, 4)``, ``keys (N, 2)`` (one PRNG key per row) -> the noisy observation
        ``(N, V, 4)``: obs + σ·N(0, 1) on present rows, clipped to [−1, 1]; absent (all-zero)
        rows unchanged. Traceable."""
        if obs.shape[-1] != len(FEATURES):
            raise ValueError(f"obs must have {len(FEATURES)} features (x, y, vx, vy) on its "
                             f"last axis, got shape {obs.shape}")
        std = jnp.asarray(self.std, obs.dtype)
        eps = jax.vmap(lambda k: jax.random.normal(k, obs.shape[1:], obs.dtype))(keys)
        present = jnp.any(obs != 0, axis=-1, keepdims=True)
        return jnp.where(present, jnp.clip(obs + std * eps, -1.0, 1.0), obs)


STATED = SensorNoise(position_m=1.0, speed_ms=0.5)
"""The consistency study's noise level: 1 m in position, 0.5 m/s in speed (module docstring)."""
