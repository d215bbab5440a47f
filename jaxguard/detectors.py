"""The paper's eleven outlier detectors with PyOD's defaults and score semantics, in JAX.

Every detector follows the scikit-learn estimator contract (hyper-parameters in ``__init__``,
``fit(X) -> self``, fitted attributes ending in ``_``) and PyOD's conventions: a higher score is
more anomalous, ``decision_scores_`` holds the training scores exactly as PyOD defines them
(for KNN, LOF and FeatureBagging the training point is excluded from its own neighbours; for
ABOD it is included, then its pairs are skipped), and ``threshold_`` / ``labels_`` come from the
``contamination`` quantile of those scores. The formulas, defaults and edge cases are those of
PyOD 3.6.7 on scikit-learn 1.9, written out in ``docs/detectors.md``.

Each detector subclasses :class:`Detector` and states its capabilities on the class:
``differentiable``, ``surrogate``, ``randomised``. :data:`NAMES`, :data:`DIFFERENTIABLE`,
:data:`SURROGATE`, :data:`RANDOMISED` and :func:`make` derive from :data:`CLASSES`, so a new
detector is one class and one entry there. ``score_fn()`` gives every detector's exact score as
a pure function of the fitted state, ``f(X: (n, p)) -> (n,)``, traceable (a guard inside a
jitted step); the differentiable ones have gradients an attack can follow. HBOS and IForest are
piecewise constant, so ``surrogate_fn(temperature)`` gives a smooth stand-in (soft bin
membership; soft tree splits), exact as the temperature goes to 0.

Numerics: arrays use JAX's default float (float32, or float64 under ``jax_enable_x64``). The
fits PyOD delegates to randomised or iterative scikit-learn code are delegated the same way, so
equal seeds give PyOD's fitted pieces: CBLOF's ``KMeans``, IForest's trees
(``IsolationForest``) and OCSVM's dual (``OneClassSVM``, libsvm); their scoring is in JAX.
MCD with p ≥ n − 1 is the closed form PyOD's FastMCD reaches (a pseudo-inverse Mahalanobis, so
the seed cannot move it); with n > p + 1 it fits scikit-learn's ``MinCovDet`` (PyOD's own code
path, same seed, same random C-steps) and scores in JAX.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Iterable
from functools import partial
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy import stats
from sklearn.base import BaseEstimator
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

ScoreFn = Callable[[jax.Array], jax.Array]
_HI = lax.Precision.HIGHEST  # full-precision matmuls on accelerators (TF32 would break parity)

# --------------------------------------------------------------------------- shared pieces




def _float() -> jnp.dtype:
    """JAX's default float: float32, or float64 under ``jax_enable_x64``."""
    return jnp.asarray(0.0).dtype


def _check_X(X: Any, what: str, n_features: int | None = None, min_rows: int = 1) -> np.ndarray:
    """Validate a feature matrix where it enters: 2-D, finite, the fitted width."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"{what}: X must be 2-D (n_samples, n_features), got shape {X.shape}")
    if X.shape[0] < min_rows:
        raise ValueError(f"{what}: X needs at least {min_rows} rows, got {X.shape[0]}")
    if X.shape[1] < 1:
        raise ValueError(f"{what}: X needs at least one feature, got shape {X.shape}")
    if n_features is not None and X.shape[1] != n_features:
        raise ValueError(
            f"{what}: X has {X.shape[1]} features, but the detector was fitted on {n_features}"
        )
    if not np.isfinite(X).all():
        raise ValueError(f"{what}: X contains NaN or infinite values")
    return X


def _sqdist(A: jax.Array, B: jax.Array) -> jax.Array:
    """Squared Euclidean distances (n, m) as ‖a‖² − 2a·b + ‖b‖², the way sklearn's brute kNN does."""
    d2 = (
        jnp.sum(A * A, 1)[:, None]
        - 2.0 * jnp.matmul(A, B.T, precision=_HI)
        + jnp.sum(B * B, 1)[None, :]
    )
    return jnp.maximum(d2, 0.0)


def _safe_sqrt(d2: jax.Array) -> jax.Array:
    """sqrt with a zero (not NaN) gradient at 0: a query can coincide with a training point."""
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


def _nearest(Q: jax.Array, X: jax.Array, k: int, exclude_self: bool = False):
    """Distances (ascending) and indices of the k nearest rows of X to each row of Q."""
    d2 = _sqdist(Q, X)
    if exclude_self:  # fit-time neighbours: the point is not its own neighbour (a duplicate is)
        d2 = d2.at[jnp.arange(Q.shape[0]), jnp.arange(Q.shape[0])].set(jnp.inf)
    neg, idx = lax.top_k(-d2, k)
    return _safe_sqrt(-neg), idx


def threshold_at_fpr(clean_scores: Any, fpr: float) -> float:
    """The alarm threshold ρ for a target false-positive rate: the (1 − fpr) quantile of scores.

    ``clean_scores`` are detector scores of held-out clean samples (not the training ones, whose
    scores are biased low for neighbour methods); numpy's default linear interpolation.
    """
    if not (isinstance(fpr, (int, float, np.floating)) and 0.0 < float(fpr) < 1.0):
        raise ValueError(f"fpr must be a number in (0, 1), got {fpr!r}")
    s = np.asarray(clean_scores, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"clean_scores must be a non-empty 1-D array, got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("clean_scores contains NaN or infinite values")
    return float(np.quantile(s, 1.0 - float(fpr)))


class Detector(BaseEstimator):
    """PyOD's BaseDetector contract on top of a pure score function of a fitted state.

    A subclass sets its flags, ``_pure(state, X, **static) -> (n,)`` (the score in jnp; its
    keyword-only arguments, from ``_static()``, are static under jit) and ``_fit(X, **pieces)``,
    which sets ``state_`` and ``decision_scores_`` in ``dtype_``; its keyword arguments are the
    fitted pieces :meth:`from_fitted` can take from elsewhere.
    """

    name: ClassVar[str]  # the registry name: PyOD's class name (AvgKNN: KNN(method='mean'))
    differentiable: ClassVar[bool] = False  # score_fn() has gradients an attacker can follow
    surrogate: ClassVar[bool] = False  # piecewise constant, with a smooth surrogate_fn(temperature)
    randomised: ClassVar[bool] = False  # the fit draws random numbers: takes random_state
    _min_rows: ClassVar[int] = 2
    _pure: ClassVar[Callable[..., jax.Array]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.name = cls.__dict__.get("name", cls.__name__)
        if "_pure" in cls.__dict__:  # one jitted copy per score; statics from its signature
            params = inspect.signature(cls._pure).parameters.values()
            static = tuple(p.name for p in params if p.kind is p.KEYWORD_ONLY)
            cls._jit = staticmethod(jax.jit(cls._pure, static_argnames=static))

    def fit(self, X: Any, y: Any = None) -> Detector:
        """Fit on clean samples X (n, p); ``y`` is ignored (unsupervised)."""
        return self._fit_checked(X, "fit", {})

    @classmethod
    def from_fitted(cls, X: Any, *pieces: Any, **params: Any) -> Detector:
        """Fit on X (n, p) with fitted pieces from elsewhere (e.g. PyOD's) instead of drawing them.

        The pieces, positional or by name, are the keyword arguments of the class's ``_fit``:
        CBLOF ``(cluster_centers, cluster_labels)`` (PyOD's ``cluster_centers_``,
        ``cluster_labels_``), FeatureBagging ``(feature_subsets,)`` (``estimators_features_``),
        IForest ``(forest,)`` (a fitted sklearn ``IsolationForest``, PyOD's ``detector_``). Other
        keyword arguments are hyper-parameters.
        """
        names = tuple(inspect.signature(cls._fit).parameters)[2:]  # after self, X
        missing = [k for k in names[len(pieces):] if k not in params]
        if len(pieces) > len(names) or missing:
            raise TypeError(f"{cls.__name__}.from_fitted(X, {', '.join(names)}, **params) got "
                            f"{len(pieces)} piece(s) by position, missing {missing}")
        given = dict(zip(names, pieces)) | {k: params.pop(k) for k in names[len(pieces):]}
        return cls(**params)._fit_checked(X, "from_fitted", given)

    def _fit_checked(self, X: Any, what: str, pieces: dict) -> Detector:
        X = _check_X(X, f"{type(self).__name__}.{what}", min_rows=self._min_rows)
        self._check_params()
        self.n_features_in_, self.dtype_ = X.shape[1], _float()
        self._fit(X, **pieces)
        return self._finish()

    def _check_params(self) -> None:
        c = self.contamination
        if not (isinstance(c, (int, float)) and 0.0 < c <= 0.5):
            raise ValueError(f"contamination must be a float in (0, 0.5], got {c!r}")

    def _finish(self) -> Detector:
        # PyOD's _process_decision_scores: percentile with linear interpolation, strict '>'.
        s = np.asarray(self.decision_scores_, dtype=np.float64)
        self.decision_scores_ = s
        self.threshold_ = float(np.percentile(s, 100.0 * (1.0 - self.contamination)))
        self.labels_ = (s > self.threshold_).astype(int)
        return self

    def _to_jnp(self, X: np.ndarray) -> jax.Array:
        return jnp.asarray(X, dtype=self.dtype_)

    def _static(self) -> dict:
        return {}

    def _score(self, X: jax.Array) -> jax.Array:
        return type(self)._jit(self.state_, X, **self._static())

    def score_fn(self) -> ScoreFn:
        """The exact score ``f(X: (n, p) jnp array) -> (n,)``, pure and jax-traceable (jit,
        vmap; grad where ``differentiable``, zero almost everywhere for HBOS and IForest)."""
        check_is_fitted(self, "decision_scores_")
        return partial(type(self)._pure, self.state_, **self._static())

    def decision_function(self, X: Any) -> np.ndarray:
        """Anomaly scores (n,) of new samples X (n, p); higher is more anomalous."""
        check_is_fitted(self, "decision_scores_")
        X = _check_X(X, f"{type(self).__name__}.decision_function", self.n_features_in_)
        return np.asarray(self._score(self._to_jnp(X)), dtype=np.float64)

    def predict(self, X: Any) -> np.ndarray:
        """PyOD's labels: 1 where the score exceeds ``threshold_`` (from ``contamination``)."""
        return (self.decision_function(X) > self.threshold_).astype(int)


# --------------------------------------------------------------------------- KNN / AvgKNN

_KNN_METHODS = ("largest", "mean", "median")


def _knn_reduce(dist: jax.Array, method: str) -> jax.Array:
    if method == "largest":
        return dist[:, -1]
    if method == "mean":
        return jnp.mean(dist, 1)
    return jnp.median(dist, 1)


def _knn_pure(state: dict, X: jax.Array, *, k: int, method: str) -> jax.Array:
    dist, _ = _nearest(X, state["X"], k)
    return _knn_reduce(dist, method)


@partial(jax.jit, static_argnames=("k", "method"))
def _knn_fit(X: jax.Array, *, k: int, method: str) -> jax.Array:
    dist, _ = _nearest(X, X, k, exclude_self=True)
    return _knn_reduce(dist, method)


class KNN(Detector):
    """k-th nearest-neighbour distance (PyOD ``KNN``): 'largest' = d_k, 'mean', 'median' of d_1..d_k."""

    differentiable = True
    _pure = staticmethod(_knn_pure)

    def __init__(self, n_neighbors: int = 5, method: str = "largest", contamination: float = 0.1):
        self.n_neighbors = n_neighbors
        self.method = method
        self.contamination = contamination

    def _check_params(self) -> None:
        super()._check_params()
        if self.method not in _KNN_METHODS:
            raise ValueError(f"method must be one of {_KNN_METHODS}, got {self.method!r}")
        if not (isinstance(self.n_neighbors, (int, np.integer)) and self.n_neighbors >= 1):
            raise ValueError(f"n_neighbors must be an int >= 1, got {self.n_neighbors!r}")

    def _fit(self, X: np.ndarray) -> None:
        if self.n_neighbors >= X.shape[0]:
            raise ValueError(
                f"{type(self).__name__}: n_neighbors={self.n_neighbors} needs more than "
                f"{self.n_neighbors} training samples, got {X.shape[0]}"
            )
        Xj = self._to_jnp(X)
        self.state_ = {"X": Xj}
        self.decision_scores_ = _knn_fit(Xj, k=self.n_neighbors, method=self.method)

    def _static(self) -> dict:
        return {"k": self.n_neighbors, "method": self.method}


class AvgKNN(KNN):
    """Mean distance to the 5 nearest training points (PyOD ``KNN(method='mean')``)."""

    def __init__(self, n_neighbors: int = 5, method: str = "mean", contamination: float = 0.1):
        super().__init__(n_neighbors=n_neighbors, method=method, contamination=contamination)


# --------------------------------------------------------------------------- LOF


def _lof_fit_state(X: jax.Array, k: int) -> tuple[dict, jax.Array]:
    """sklearn LocalOutlierFactor.fit: self-excluded neighbours, lrd with its 1e-10 floor."""
    dist, idx = _nearest(X, X, k, exclude_self=True)
    kdist = dist[:, -1]
    lrd = 1.0 / (jnp.mean(jnp.maximum(dist, kdist[idx]), 1) + 1e-10)
    lof = jnp.mean(lrd[idx] / lrd[:, None], 1)
    return {"X": X, "kdist": kdist, "lrd": lrd}, lof


def _lof_pure(state: dict, X: jax.Array, *, k: int) -> jax.Array:
    dist, idx = _nearest(X, state["X"], k)
    lrd_x = 1.0 / (jnp.mean(jnp.maximum(dist, state["kdist"][idx]), 1) + 1e-10)
    return jnp.mean(state["lrd"][idx] / lrd_x[:, None], 1)


_lof_fit = jax.jit(_lof_fit_state, static_argnames=("k",))


def _lof_k(n_neighbors: int, n: int) -> int:
    # sklearn clips n_neighbors to n − 1 (with a warning) rather than failing.
    return max(1, min(n_neighbors, n - 1))


class LOF(Detector):
    """Local outlier factor, k = 20 (PyOD ``LOF`` = sklearn ``LocalOutlierFactor(novelty=True)``)."""

    differentiable = True
    _pure = staticmethod(_lof_pure)

    def __init__(self, n_neighbors: int = 20, contamination: float = 0.1):
        self.n_neighbors = n_neighbors
        self.contamination = contamination

    def _check_params(self) -> None:
        super()._check_params()
        if not (isinstance(self.n_neighbors, (int, np.integer)) and self.n_neighbors >= 1):
            raise ValueError(f"n_neighbors must be an int >= 1, got {self.n_neighbors!r}")

    def _fit(self, X: np.ndarray) -> None:
        self.n_neighbors_ = _lof_k(self.n_neighbors, X.shape[0])
        Xj = self._to_jnp(X)
        self.state_, self.decision_scores_ = _lof_fit(Xj, k=self.n_neighbors_)

    def _static(self) -> dict:
        return {"k": self.n_neighbors_}


# --------------------------------------------------------------------------- FeatureBagging

_MAX_INT = np.iinfo(np.int32).max


def feature_bagging_subsets(
    n_features: int, n_estimators: int = 10, max_features: float = 1.0, random_state=0
) -> list[np.ndarray]:
    """PyOD FeatureBagging's feature subsets, drawn with its exact RNG calls.

    Seeds ``RandomState(random_state).randint(2**31 − 1, size=n_estimators)``; estimator i draws
    its size uniformly in [p // 2, max_features_] and the features without replacement.
    """
    from sklearn.utils import check_random_state
    from sklearn.utils.random import sample_without_replacement

    rs = check_random_state(random_state)
    lo = int(0.5 * n_features)
    hi = max_features if isinstance(max_features, (int, np.integer)) else int(max_features * n_features)
    if not lo <= hi <= n_features:
        raise ValueError(f"max_features must give a count in [{lo}, {n_features}], got {max_features!r}")
    seeds = rs.randint(_MAX_INT, size=n_estimators)
    out = []
    for s in seeds:
        r = np.random.RandomState(s)
        m = r.randint(lo, hi + 1)
        out.append(np.asarray(sample_without_replacement(n_features, m, random_state=r)))
    return out


def _fb_pure(state: dict, X: jax.Array, *, k: int, combination: str) -> jax.Array:
    # A 0/1 feature mask gives the subset's distances without a per-subset shape (one compile).
    scores = jax.vmap(lambda st, m: _lof_pure(st, X * m, k=k))(state["lof"], state["masks"])
    return jnp.mean(scores, 0) if combination == "average" else jnp.max(scores, 0)


@partial(jax.jit, static_argnames=("k",))
def _fb_fit(X: jax.Array, masks: jax.Array, *, k: int):
    return jax.vmap(lambda m: _lof_fit_state(X * m, k))(masks)


class FeatureBagging(Detector):
    """Average of 10 LOFs (k = 20) on random feature subsets of size in [p/2, p] (PyOD defaults).

    The subsets are drawn as PyOD draws them (:func:`feature_bagging_subsets`), so the same
    ``random_state`` gives PyOD's subsets; :meth:`from_fitted` takes subsets from elsewhere.
    """

    differentiable = True
    randomised = True
    _pure = staticmethod(_fb_pure)

    def __init__(
        self,
        n_estimators: int = 10,
        max_features: float = 1.0,
        n_neighbors: int = 20,
        combination: str = "average",
        contamination: float = 0.1,
        random_state: int | None = 0,
    ):
        self.n_estimators = n_estimators
        self.max_features = max_features
        self.n_neighbors = n_neighbors
        self.combination = combination
        self.contamination = contamination
        self.random_state = random_state

    def _check_params(self) -> None:
        super()._check_params()
        if self.combination not in ("average", "max"):
            raise ValueError(f"combination must be 'average' or 'max', got {self.combination!r}")
        if not (isinstance(self.n_estimators, (int, np.integer)) and self.n_estimators >= 1):
            raise ValueError(f"n_estimators must be an int >= 1, got {self.n_estimators!r}")

    def _fit(self, X: np.ndarray, feature_subsets: list[np.ndarray] | None = None) -> None:
        p = X.shape[1]
        if p < 2:
            raise ValueError(f"FeatureBagging needs at least 2 features, got {p}")
        if feature_subsets is None:
            feature_subsets = feature_bagging_subsets(
                p, self.n_estimators, self.max_features, self.random_state)
        subsets = list(feature_subsets)
        masks = np.zeros((len(subsets), p))
        for i, f in enumerate(subsets):
            f = np.asarray(f)
            if f.ndim != 1 or f.size == 0 or f.min() < 0 or f.max() >= p:
                raise ValueError(f"feature subset {i} must be indices in [0, {p}), got {f!r}")
            masks[i, f] = 1.0
        self.estimators_features_ = [np.asarray(f) for f in subsets]
        self.n_neighbors_ = _lof_k(self.n_neighbors, X.shape[0])
        Xj = self._to_jnp(X)
        mj = jnp.asarray(masks, dtype=self.dtype_)
        lof_state, lof_scores = _fb_fit(Xj, mj, k=self.n_neighbors_)
        self.state_ = {"lof": lof_state, "masks": mj}
        self.decision_scores_ = (
            jnp.mean(lof_scores, 0) if self.combination == "average" else jnp.max(lof_scores, 0)
        )

    def _static(self) -> dict:
        return {"k": self.n_neighbors_, "combination": self.combination}


# --------------------------------------------------------------------------- ABOD (fast)


def _abod_pure(state: dict, X: jax.Array, *, k: int, exclude_self: bool = False) -> jax.Array:
    Xt = state["X"]
    _, idx = _nearest(X, Xt, k, exclude_self=exclude_self)
    nb = Xt[idx]  # (n, k, p)
    A = nb - X[:, None, :]
    G = jnp.einsum("nkp,nlp->nkl", A, A, precision=_HI)
    sq = jnp.diagonal(G, axis1=1, axis2=2)
    # PyOD skips every pair that contains a copy of the point itself (array_equal): a duplicate
    # training row, or the query's own row if a neighbour search returns it.
    same = jnp.all(nb == X[:, None, :], -1)
    sq = jnp.where(same, 1.0, sq)
    iu, ju = np.triu_indices(k, 1)
    w = G[:, iu, ju] / sq[:, iu] / sq[:, ju]
    valid = ~(same[:, iu] | same[:, ju])
    cnt = jnp.sum(valid, 1)
    mean = jnp.sum(jnp.where(valid, w, 0.0), 1) / cnt
    var = jnp.sum(jnp.where(valid, (w - mean[:, None]) ** 2, 0.0), 1) / cnt  # np.var, ddof=0
    return -var


class ABOD(Detector):
    """Fast angle-based outlier factor over the 5 nearest training points (PyOD ``ABOD``).

    score = −Var_{(a, b)} ⟨a − x, b − x⟩ / (‖a − x‖² ‖b − x‖²) over neighbour pairs that do not
    contain x itself. Training scores use the 5 nearest OTHER training points, as new points
    do (PyOD ≥ 3.6.9, whose fit queries ``kneighbors()`` without X; 2.0.7–3.6.7 queried
    ``kneighbors(X_train)``, counted each point as its own first neighbour and scored it on 6
    pairs of 4 neighbours). Only ``decision_scores_``, ``threshold_`` and ``labels_`` of the
    training set depend on it; no study uses them.
    """

    differentiable = True
    _pure = staticmethod(_abod_pure)

    def __init__(self, n_neighbors: int = 5, method: str = "fast", contamination: float = 0.1):
        self.n_neighbors = n_neighbors
        self.method = method
        self.contamination = contamination

    def _check_params(self) -> None:
        super()._check_params()
        if self.method != "fast":
            raise ValueError(f"only method='fast' (PyOD's default) is implemented, got {self.method!r}")
        if not (isinstance(self.n_neighbors, (int, np.integer)) and self.n_neighbors >= 2):
            raise ValueError(f"n_neighbors must be an int >= 2, got {self.n_neighbors!r}")

    def _fit(self, X: np.ndarray) -> None:
        self.n_neighbors_ = min(self.n_neighbors, X.shape[0] - 1)  # PyOD clips to n − 1
        Xj = self._to_jnp(X)
        self.state_ = {"X": Xj}
        self.decision_scores_ = _abod_fit(self.state_, Xj, k=self.n_neighbors_)

    def _static(self) -> dict:
        return {"k": self.n_neighbors_}


@partial(jax.jit, static_argnames=("k",))
def _abod_fit(state: dict, X: jax.Array, *, k: int) -> jax.Array:
    return _abod_pure(state, X, k=k, exclude_self=True)


# --------------------------------------------------------------------------- HBOS


def _histogram_edges(X: np.ndarray, n_bins: int) -> np.ndarray:
    """np.histogram's equal-width edges per feature (n_bins + 1, p), on the host: XLA may fuse
    linspace's arange·step + start into an FMA, moving an edge by one ulp and a value across it."""
    lo, hi = X.min(0), X.max(0)
    const = lo == hi  # np.histogram widens an empty range to v ± 0.5
    lo, hi = np.where(const, lo - 0.5, lo), np.where(const, hi + 0.5, hi)
    return np.linspace(lo, hi, n_bins + 1, axis=0).astype(X.dtype)


@partial(jax.jit, static_argnames=("n_bins",))
def _hbos_fit(X: jax.Array, edges: jax.Array, alpha: float, *, n_bins: int):
    n = X.shape[0]
    # np.histogram bins are [e_k, e_{k+1}) with the last one closed.
    b = jax.vmap(lambda e, x: jnp.searchsorted(e, x, side="right"), in_axes=(1, 1), out_axes=1)(
        edges, X
    )
    b = jnp.clip(b - 1, 0, n_bins - 1)
    counts = jnp.sum(jax.nn.one_hot(b, n_bins, dtype=X.dtype), 0).T  # (n_bins, p)
    hist = counts / jnp.diff(edges, axis=0) / n
    return edges, hist, jnp.log2(hist + alpha)


def _hbos_pure(state: dict, X: jax.Array, *, tol: float) -> jax.Array:
    edges, L = state["edges"], state["log_hist"]  # (B + 1, p), (B, p)
    B = L.shape[0]
    # np.digitize(right=True): b = k means e_{k−1} < x <= e_k (one bin lower than np.histogram
    # on an interior edge: PyOD's quirk, kept).
    b = jax.vmap(lambda e, x: jnp.searchsorted(e, x, side="left"), in_axes=(1, 1), out_axes=1)(
        edges, X
    )
    Lt = L.T
    cols = jnp.arange(L.shape[1])[None, :]
    inside = Lt[cols, jnp.clip(b - 1, 0, B - 1)]
    lmin = L.min(0)[None, :]
    near_lo = edges[0] - X <= (edges[1] - edges[0]) * tol
    near_hi = X - edges[-1] <= (edges[-1] - edges[-2]) * tol
    below = jnp.where(near_lo, L[0][None, :], lmin)
    above = jnp.where(near_hi, L[-1][None, :], lmin)
    s = jnp.where(b == 0, below, jnp.where(b == B + 1, above, inside))
    return -jnp.sum(s, 1)


class HBOS(Detector):
    """Histogram-based outlier score, 10 equal-width bins per feature (PyOD ``HBOS``).

    score = −Σ_j log2(density_j(x_j) + α) with PyOD's out-of-range tolerance rule.
    """

    surrogate = True
    _pure = staticmethod(_hbos_pure)
    _min_rows = 1

    def __init__(self, n_bins: int = 10, alpha: float = 0.1, tol: float = 0.5, contamination: float = 0.1):
        self.n_bins = n_bins
        self.alpha = alpha
        self.tol = tol
        self.contamination = contamination

    def _check_params(self) -> None:
        super()._check_params()
        if not (isinstance(self.n_bins, (int, np.integer)) and self.n_bins >= 2):
            raise ValueError(f"n_bins must be an int >= 2 ('auto' is not implemented), got {self.n_bins!r}")

    def _fit(self, X: np.ndarray) -> None:
        Xj = self._to_jnp(X)
        edges = jnp.asarray(_histogram_edges(np.asarray(Xj), int(self.n_bins)))
        edges, hist, L = _hbos_fit(Xj, edges, self.alpha, n_bins=int(self.n_bins))
        self.state_ = {"edges": edges, "log_hist": L}
        self.bin_edges_, self.hist_ = np.asarray(edges), np.asarray(hist)  # (n_bins [+ 1], p), as PyOD
        self.decision_scores_ = self._score(Xj)

    def _static(self) -> dict:
        return {"tol": float(self.tol)}

    def surrogate_fn(self, temperature: float = 0.1) -> ScoreFn:
        """A smooth stand-in: x_j belongs to bin k with weight σ((x − e_k)/τ) − σ((x − e_k+1)/τ),
        τ = temperature × bin width, and to "out of range" (PyOD's lowest log-density) with the
        rest; score = −Σ_j Σ_k weight · log2(density + α). Without PyOD's tolerance band just
        outside the range, it tends to the exact score as the temperature goes to 0."""
        check_is_fitted(self, "state_")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        edges, L = self.state_["edges"], self.state_["log_hist"]
        tau = temperature * (edges[1] - edges[0])  # (p,)
        lmin = L.min(0)

        def f(X):
            cdf = jax.nn.sigmoid((X[:, None, :] - edges[None]) / tau)  # (n, B + 1, p)
            w = cdf[:, :-1] - cdf[:, 1:]  # (n, B, p): soft membership of each bin
            inside = jnp.sum(w * L[None], 1) + (1.0 - jnp.sum(w, 1)) * lmin
            return -jnp.sum(inside, 1)

        return f


# --------------------------------------------------------------------------- IForest


def _average_path_length(m: np.ndarray) -> np.ndarray:
    """c(m): mean path length of an unsuccessful BST search (sklearn's _average_path_length)."""
    m = np.asarray(m, dtype=np.float64)
    out = np.zeros_like(m)
    out[m == 2] = 1.0
    big = m > 2
    out[big] = 2.0 * (np.log(m[big] - 1.0) + np.euler_gamma) - 2.0 * (m[big] - 1.0) / m[big]
    return out


def _forest_arrays(forest, n_features: int, dtype) -> tuple[dict, int, float]:
    """Export a fitted sklearn IsolationForest as padded node arrays (T, M) for a JAX traversal."""
    trees = [e.tree_ for e in forest.estimators_]
    M = max(t.node_count for t in trees)
    T = len(trees)
    feat = np.zeros((T, M), np.int32)
    thr = np.zeros((T, M), np.float64)
    left = np.full((T, M), -1, np.int32)
    right = np.full((T, M), -1, np.int32)
    value = np.zeros((T, M), np.float64)
    subsample = getattr(forest, "_max_features", n_features) != n_features
    for i, (t, est_feat) in enumerate(zip(trees, forest.estimators_features_)):
        c = t.node_count
        if hasattr(forest, "_decision_path_lengths"):  # sklearn >= 1.6 precomputes them in fit
            depth = np.asarray(forest._decision_path_lengths[i], np.float64)
        else:
            depth = np.zeros(c, np.float64)
            depth[0] = 1.0  # sklearn counts nodes on the decision path, root included
            for node in range(c):  # children always have larger ids than their parent
                for ch in (t.children_left[node], t.children_right[node]):
                    if ch >= 0:
                        depth[ch] = depth[node] + 1.0
        f = np.where(t.feature[:c] >= 0, t.feature[:c], 0)
        feat[i, :c] = np.asarray(est_feat)[f] if subsample else f
        thr[i, :c] = t.threshold[:c]
        left[i, :c], right[i, :c] = t.children_left[:c], t.children_right[:c]
        value[i, :c] = depth + _average_path_length(t.n_node_samples[:c]) - 1.0
    if np.dtype(dtype) == np.float32:
        # sklearn compares float32(x) <= float64 threshold; rounding the threshold DOWN to float32
        # gives the same decision for every float32 x.
        t32 = thr.astype(np.float32)
        t32 = np.where(t32 > thr, np.nextafter(t32, np.float32(-np.inf)), t32)
        thr = t32
    state = {
        "feature": jnp.asarray(feat), "threshold": jnp.asarray(thr, dtype=dtype),
        "left": jnp.asarray(left), "right": jnp.asarray(right),
        "value": jnp.asarray(value, dtype=dtype),
    }
    depth_max = max(t.max_depth for t in trees)
    return state, depth_max, float(_average_path_length(np.array([forest.max_samples_]))[0])


def _iforest_pure(state: dict, X: jax.Array, *, depth: int) -> jax.Array:
    Xq = X.astype(jnp.float32).astype(X.dtype)  # sklearn trees see float32 inputs
    T = state["feature"].shape[0]
    rows = jnp.arange(X.shape[0])[None, :]
    tix = jnp.arange(T)[:, None]
    node = jnp.zeros((T, X.shape[0]), jnp.int32)

    def step(node, _):
        f = state["feature"][tix, node]
        go_left = Xq[rows, f] <= state["threshold"][tix, node]
        child = jnp.where(go_left, state["left"][tix, node], state["right"][tix, node])
        return jnp.where(child >= 0, child, node), None

    node, _ = lax.scan(step, node, None, length=depth)
    path = jnp.sum(state["value"][tix, node], 0)
    s = 2.0 ** (-(path / (T * state["c_psi"])))
    return s + state["offset"]  # PyOD: −(score_samples − offset_)


class IForest(Detector):
    """Isolation forest, 100 trees of 256 samples (PyOD ``IForest`` = sklearn ``IsolationForest``).

    The trees are grown by scikit-learn (same seed → PyOD's trees) and evaluated in JAX;
    score = 2^(−mean path / c(ψ)) + offset_, with offset_ the contamination percentile of the
    training ``score_samples`` as sklearn sets it. :meth:`from_fitted` takes a fitted forest.
    """

    surrogate = True
    randomised = True
    _pure = staticmethod(_iforest_pure)

    def __init__(
        self,
        n_estimators: int = 100,
        max_samples: float | str = "auto",
        max_features: float = 1.0,
        bootstrap: bool = False,
        contamination: float = 0.1,
        random_state: int | None = 0,
    ):
        self.n_estimators = n_estimators
        self.max_samples = max_samples
        self.max_features = max_features
        self.bootstrap = bootstrap
        self.contamination = contamination
        self.random_state = random_state

    def _fit(self, X: np.ndarray, forest=None) -> None:
        if forest is None:
            from sklearn.ensemble import IsolationForest

            forest = IsolationForest(
                n_estimators=self.n_estimators, max_samples=self.max_samples,
                contamination=self.contamination, max_features=self.max_features,
                bootstrap=self.bootstrap, random_state=self.random_state,
            ).fit(X)
        elif getattr(forest, "n_features_in_", X.shape[1]) != X.shape[1]:
            raise ValueError(f"forest was fitted on {forest.n_features_in_} features, "
                             f"X has {X.shape[1]}")
        state, self.depth_, c_psi = _forest_arrays(forest, X.shape[1], self.dtype_)
        state["c_psi"] = jnp.asarray(c_psi, self.dtype_)
        state["offset"] = jnp.asarray(0.0, self.dtype_)
        self.state_ = state
        Xj = self._to_jnp(X)
        s = np.asarray(self._score(Xj), np.float64)
        # sklearn: offset_ = percentile(score_samples(X_train), 100·contamination), score_samples = −s
        self.offset_ = float(np.percentile(-s, 100.0 * self.contamination))
        self.state_["offset"] = jnp.asarray(self.offset_, self.dtype_)
        self.estimators_ = forest.estimators_
        self.decision_scores_ = s + self.offset_

    def _static(self) -> dict:
        return {"depth": self.depth_}

    def surrogate_fn(self, temperature: float = 0.1) -> ScoreFn:
        """A smooth stand-in: every split x_f <= t goes left with probability σ((t − x_f)/τ),
        τ = temperature (features are standardised), so a point reaches each leaf with the
        product of its path's probabilities; score = 2^(−E[path] / c(ψ)) + offset, with
        E[path] the expected path length (leaf depth + c(leaf size), as the exact score).
        Exact as the temperature goes to 0."""
        check_is_fitted(self, "state_")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        st = self.state_
        left, right = np.asarray(st["left"]), np.asarray(st["right"])
        T, M = left.shape
        parent = np.zeros((T, M), np.int32)
        side = np.zeros((T, M), np.float32)  # −1: left child of its parent, +1: right, 0: root
        for t in range(T):
            for node in range(M):
                for ch, sgn in ((left[t, node], -1.0), (right[t, node], 1.0)):
                    if ch >= 0:
                        parent[t, ch], side[t, ch] = node, sgn
        leaf = jnp.asarray((left < 0) & (side != 0) | (np.arange(M)[None] == 0) & (left[:, :1] < 0))
        parent, side = jnp.asarray(parent), jnp.asarray(side)
        pf = jnp.take_along_axis(st["feature"], parent, 1)  # the split feature of each parent
        pt = jnp.take_along_axis(st["threshold"], parent, 1)
        value, depth, c_psi, offset = st["value"], self.depth_, st["c_psi"], st["offset"]
        tix = jnp.arange(T)[:, None]

        def f(X):
            # gate[t, m, i]: probability that row i, at node m's parent, goes to m's side
            gate = jax.nn.sigmoid(side[..., None] * (X.T[pf] - pt[..., None]) / temperature)
            gate = jnp.where(side[..., None] == 0, 1.0, gate)
            p = gate  # reach probabilities: exact to depth 1 (the root's gate is 1) ...
            for _ in range(depth - 1):  # ... and one tree level deeper per pass
                p = p[tix, parent] * gate
            path = jnp.sum(jnp.where(leaf[..., None], p * value[..., None], 0.0), (0, 1))
            return 2.0 ** (-(path / (T * c_psi))) + offset

        return f


# --------------------------------------------------------------------------- CBLOF


def _cblof_pure(state: dict, X: jax.Array, labels: jax.Array | None = None) -> jax.Array:
    C = state["centers"]
    diff = X[:, None, :] - C[None, :, :]
    d = _safe_sqrt(jnp.sum(diff * diff, -1))  # exact differences, as cdist does: (n, K)
    if labels is None:  # KMeans.predict: the nearest centre
        labels = jnp.argmin(_sqdist(X, C), 1)
    own = jnp.take_along_axis(d, labels[:, None], 1)[:, 0]
    to_large = jnp.min(jnp.where(state["is_large"][None, :], d, jnp.inf), 1)
    s = jnp.where(state["is_large"][labels], own, to_large)
    return s * state["weights"][labels]


def _split_clusters(sizes: np.ndarray, n: int, alpha: float, beta: float) -> np.ndarray:
    """PyOD's large/small split: first i in both the α and β lists, else α, else β."""
    order = np.argsort(-sizes, kind="stable")  # numpy's sort of ≤ 16 items is an insertion sort
    a_list, b_list = [], []
    for i in range(1, len(sizes)):
        if sizes[order[:i]].sum() >= n * alpha:
            a_list.append(i)
        if sizes[order[i - 1]] / sizes[order[i]] >= beta:
            b_list.append(i)
    both = sorted(set(a_list) & set(b_list))
    if both:
        b = both[0]
    elif a_list:
        b = a_list[0]
    elif b_list:
        b = b_list[0]
    else:
        raise ValueError("CBLOF could not split the clusters into large and small; change n_clusters")
    is_large = np.zeros(len(sizes), bool)
    is_large[order[:b]] = True
    return is_large


class CBLOF(Detector):
    """Cluster-based local outlier factor, KMeans(8), α = 0.9, β = 5 (PyOD ``CBLOF``).

    score = distance to the own centre for a point of a large cluster, else to the nearest
    large centre. KMeans is sklearn's (same seed → PyOD's clusters); :meth:`from_fitted` takes
    centres and labels from elsewhere.
    """

    differentiable = True
    randomised = True
    _pure = staticmethod(_cblof_pure)

    def __init__(
        self,
        n_clusters: int = 8,
        alpha: float = 0.9,
        beta: float = 5,
        use_weights: bool = False,
        contamination: float = 0.1,
        random_state: int | None = 0,
    ):
        self.n_clusters = n_clusters
        self.alpha = alpha
        self.beta = beta
        self.use_weights = use_weights
        self.contamination = contamination
        self.random_state = random_state

    def _check_params(self) -> None:
        super()._check_params()
        if not 0 < self.alpha < 1:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha!r}")
        if not self.beta > 1:
            raise ValueError(f"beta must be > 1, got {self.beta!r}")

    def _fit(self, X: np.ndarray, cluster_centers=None, cluster_labels=None) -> None:
        centers, labels = cluster_centers, cluster_labels
        if centers is None:
            from sklearn.cluster import KMeans

            if X.shape[0] < self.n_clusters:
                raise ValueError(f"CBLOF needs n_samples >= n_clusters={self.n_clusters}, got {X.shape[0]}")
            km = KMeans(n_clusters=self.n_clusters, random_state=self.random_state).fit(X)
            centers, labels = km.cluster_centers_, km.labels_
        centers = np.asarray(centers, np.float64)
        labels = np.asarray(labels, np.int64)
        if centers.ndim != 2 or centers.shape[1] != X.shape[1]:
            raise ValueError(f"cluster centres must be (K, {X.shape[1]}), got {centers.shape}")
        if labels.shape != (X.shape[0],) or labels.min() < 0 or labels.max() >= len(centers):
            raise ValueError(f"cluster labels must be ({X.shape[0]},) ints in [0, {len(centers)})")
        sizes = np.bincount(labels, minlength=len(centers))
        self.cluster_centers_, self.cluster_labels_, self.cluster_sizes_ = centers, labels, sizes
        is_large = _split_clusters(sizes, X.shape[0], self.alpha, self.beta)
        self.large_cluster_labels_ = np.flatnonzero(is_large)
        self.state_ = {
            "centers": jnp.asarray(centers, self.dtype_),
            "is_large": jnp.asarray(is_large),
            "weights": jnp.asarray(sizes if self.use_weights else np.ones_like(sizes), self.dtype_),
        }
        self.decision_scores_ = _cblof_pure(self.state_, self._to_jnp(X), jnp.asarray(labels))


# --------------------------------------------------------------------------- OCSVM


def _ocsvm_pure(state: dict, X: jax.Array) -> jax.Array:
    K = jnp.exp(-state["gamma"] * _sqdist(X, state["sv"]))
    return state["rho"] - jnp.matmul(K, state["alpha"], precision=_HI)


class OCSVM(Detector):
    """One-class SVM, RBF kernel, γ = 1/p ('auto'), ν = 0.5 (PyOD ``OCSVM``).

    Fitted by sklearn's ``OneClassSVM`` (libsvm); score = ρ − Σ_i α_i exp(−γ‖x − x_i‖²) over the
    support vectors, i.e. −``decision_function`` of sklearn.
    """

    differentiable = True
    _pure = staticmethod(_ocsvm_pure)

    def __init__(self, nu: float = 0.5, gamma: float | str = "auto", tol: float = 1e-3, contamination: float = 0.1):
        self.nu = nu
        self.gamma = gamma
        self.tol = tol
        self.contamination = contamination

    def _fit(self, X: np.ndarray) -> None:
        from sklearn.svm import OneClassSVM

        svm = OneClassSVM(kernel="rbf", gamma=self.gamma, nu=self.nu, tol=self.tol).fit(X)
        self.gamma_ = float(svm._gamma)
        self.support_vectors_ = svm.support_vectors_
        self.dual_coef_ = svm.dual_coef_[0]
        self.rho_ = float(-svm.intercept_[0])
        self.state_ = {
            "sv": jnp.asarray(self.support_vectors_, self.dtype_),
            "alpha": jnp.asarray(self.dual_coef_, self.dtype_),
            "rho": jnp.asarray(self.rho_, self.dtype_),
            "gamma": jnp.asarray(self.gamma_, self.dtype_),
        }
        self.decision_scores_ = self._score(self._to_jnp(X))


# --------------------------------------------------------------------------- MCD


def _mcd_pure(state: dict, X: jax.Array) -> jax.Array:
    # (x − μ)ᵀ P (x − μ) with P = WᵀW: the whitening form keeps float32 usable when P spans
    # eigenvalues over many decades.
    Z = jnp.matmul(X - state["location"], state["W"].T, precision=_HI)
    return jnp.sum(Z * Z, 1)


@jax.jit
def _mcd_closed_form(X: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
    n, p = X.shape
    mu = jnp.mean(X, 0)
    _, s, vt = jnp.linalg.svd(X - mu, full_matrices=False)
    # pinvh(c·S), S = XcᵀXc / n, from the SVD of Xc: eigenvalues c·s²/n; the null direction
    # from centring (s ≈ rounding) is dropped, as pinvh's relative cutoff does in float64.
    keep = s > max(n, p) * jnp.finfo(X.dtype).eps * s[0]
    scale = jnp.where(keep, jnp.sqrt(n / c) / jnp.where(keep, s, 1.0), 0.0)
    return mu, scale[:, None] * vt


def mcd_consistency_factor(n_features: int, alpha: float = 0.975) -> float:
    """c_α = α / F_{χ²_{p+2}}(χ²_p⁻¹(α)): sklearn ≥ 1.8's factor on the reweighted covariance."""
    return float(alpha / stats.chi2.cdf(stats.chi2.ppf(alpha, n_features), n_features + 2))


class MCD(Detector):
    """Minimum covariance determinant, squared robust Mahalanobis distance (PyOD ``MCD``).

    With p ≥ n − 1 (500 hidden states of 512 units) PyOD's FastMCD keeps every point, so the
    estimate is the closed form μ = mean, Σ = c_{0.975}·(biased covariance), P = pinv(Σ), computed
    here in JAX in well under a second (PyOD spends 0.5–2 min on random C-steps that cannot move).
    With n > p + 1 the fit is sklearn's ``MinCovDet`` (what PyOD runs: same seed, same estimate)
    and only the scoring is JAX.
    """

    differentiable = True
    randomised = True
    _pure = staticmethod(_mcd_pure)

    def __init__(self, support_fraction: float | None = None, contamination: float = 0.1, random_state: int | None = 0):
        self.support_fraction = support_fraction
        self.contamination = contamination
        self.random_state = random_state

    def _fit(self, X: np.ndarray) -> None:
        n, p = X.shape
        Xj = self._to_jnp(X)
        self.closed_form_ = self.support_fraction is None and p >= n - 1
        if self.closed_form_:
            c = mcd_consistency_factor(p)
            mu, W = _mcd_closed_form(Xj, jnp.asarray(c, self.dtype_))
        else:
            from sklearn.covariance import MinCovDet

            mcd = MinCovDet(support_fraction=self.support_fraction, random_state=self.random_state).fit(X)
            # precision_ = pinvh(covariance_); factor it as WᵀW with pinvh's cutoff.
            lam, U = np.linalg.eigh(mcd.covariance_)
            keep = np.abs(lam) > p * np.finfo(np.float64).eps * np.abs(lam).max()
            W = (U[:, keep] / np.sqrt(lam[keep])).T
            mu, W = jnp.asarray(mcd.location_, self.dtype_), jnp.asarray(W, self.dtype_)
        self.location_ = np.asarray(mu, np.float64)
        self.state_ = {"location": mu, "W": W}
        self.decision_scores_ = self._score(Xj)


# --------------------------------------------------------------------------- PCA


def _pca_pure(state: dict, X: jax.Array) -> jax.Array:
    Z = (X - state["mean"]) / state["scale"]
    V = state["components"]
    # scipy cdist from z to each unit eigenvector taken as a point (not a projection).
    d2 = jnp.sum(Z * Z, 1)[:, None] - 2.0 * jnp.matmul(Z, V.T, precision=_HI) + jnp.sum(V * V, 1)[None, :]
    return jnp.sum(_safe_sqrt(jnp.maximum(d2, 0.0)) / state["w"][None, :], 1)


@partial(jax.jit, static_argnames=("n_selected",))
def _pca_fit(X: jax.Array, *, n_selected: int | None):
    n = X.shape[0]
    eps = jnp.finfo(X.dtype).eps
    mean = jnp.mean(X, 0)
    var = jnp.mean((X - mean) ** 2, 0)
    # StandardScaler: a feature indistinguishable from a constant keeps scale 1.
    const = var <= n * eps * var + (n * mean * eps) ** 2
    scale = jnp.where(const, 1.0, jnp.sqrt(var))
    Z = (X - mean) / scale
    _, s, vt = jnp.linalg.svd(Z - jnp.mean(Z, 0), full_matrices=False)
    # svd_flip(u_based_decision=False), sklearn >= 1.5: largest |entry| of each row positive.
    big = jnp.argmax(jnp.abs(vt), 1)
    vt = vt * jnp.sign(vt[jnp.arange(vt.shape[0]), big])[:, None]
    # With n <= p the last singular value is rounding noise (≈ eps·s_max); the floor keeps its
    # weight finite in float32 (PyOD's is ~1e-34 there, equally arbitrary).
    s = jnp.maximum(s, eps * s[0])
    lam = s * s / (n - 1)
    w = lam / jnp.sum(lam)
    if n_selected is not None:
        vt, w = vt[-n_selected:], w[-n_selected:]
    return {"mean": mean, "scale": scale, "components": vt, "w": w}


class PCA(Detector):
    """PCA outlier score on standardised data (PyOD ``PCA``): Σ_j ‖z − v_j‖ / w_j over all
    components, w the explained-variance ratio, sklearn ≥ 1.5's sign convention."""

    differentiable = True
    _pure = staticmethod(_pca_pure)

    def __init__(self, n_selected_components: int | None = None, contamination: float = 0.1):
        self.n_selected_components = n_selected_components
        self.contamination = contamination

    def _fit(self, X: np.ndarray) -> None:
        r = min(X.shape)
        k = self.n_selected_components
        if k is not None and not (isinstance(k, (int, np.integer)) and 1 <= k <= r):
            raise ValueError(f"n_selected_components must be None or an int in [1, {r}], got {k!r}")
        Xj = self._to_jnp(X)
        self.state_ = _pca_fit(Xj, n_selected=None if k is None else int(k))
        self.components_ = np.asarray(self.state_["components"])
        self.w_components_ = np.asarray(self.state_["w"])
        self.decision_scores_ = self._score(Xj)


# --------------------------------------------------------------------------- registry

CLASSES: tuple[type[Detector], ...] = (
    ABOD, CBLOF, FeatureBagging, HBOS, IForest, KNN, AvgKNN, LOF, MCD, OCSVM, PCA,
)
"""The paper's eleven, in the order the reports list them; the name lists below derive from it."""
NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
DIFFERENTIABLE: tuple[str, ...] = tuple(c.name for c in CLASSES if c.differentiable)
SURROGATE: tuple[str, ...] = tuple(c.name for c in CLASSES if c.surrogate)
RANDOMISED: tuple[str, ...] = tuple(c.name for c in CLASSES if c.randomised)
# by name: the paper's eleven and any detector added with register() (the one mutable piece)
_REGISTRY: dict[str, type[Detector]] = {c.name: c for c in CLASSES}


def register(cls: type[Detector]) -> type[Detector]:
    """Make a :class:`Detector` subclass written elsewhere reachable by its ``name``.

    After ``register`` (usable as a class decorator) :func:`make`, :func:`check_names` and
    :func:`fit_detectors`, hence the studies' detector lists, accept ``cls.name``; its
    capabilities are read off the class (``make(name).differentiable``). :data:`NAMES` and the
    capability tuples stay the paper's eleven. :func:`unregister` removes it again.
    """
    if not (isinstance(cls, type) and issubclass(cls, Detector) and hasattr(cls, "_pure")):
        raise TypeError(f"register takes a Detector subclass with a _pure score, got {cls!r}")
    if _REGISTRY.setdefault(cls.name, cls) is not cls:
        raise ValueError(f"detector name {cls.name!r} is taken by {_REGISTRY[cls.name]!r}")
    return cls


def unregister(name: str) -> None:
    """Remove a detector added with :func:`register` (the paper's eleven stay)."""
    if name in NAMES or name not in _REGISTRY:
        raise ValueError(f"{name!r} is not a registered extra detector: have "
                         f"{sorted(set(_REGISTRY) - set(NAMES))}")
    del _REGISTRY[name]


def make(name: str, **params: Any) -> Detector:
    """A detector by name (:data:`NAMES`: PyOD's class names, "AvgKNN" for KNN with
    method='mean'; or a :func:`register`-ed one) with PyOD's defaults; keyword arguments
    override hyper-parameters (the :data:`RANDOMISED` ones take ``random_state``, default 0)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown detector {name!r}: expected one of {', '.join(_REGISTRY)}")
    cls = _REGISTRY[name]
    bad = sorted(set(params) - set(cls._get_param_names()))
    if bad:
        raise ValueError(f"{name} has no hyper-parameter(s) {bad}: expected from "
                         f"{', '.join(cls._get_param_names())}")
    return cls(**params)


def check_names(names: Iterable[str]) -> list[str]:
    """``names`` as a list, each checked against the registry (an unknown one is an error)."""
    names = list(names)
    bad = [n for n in names if n not in _REGISTRY]
    if bad:
        raise ValueError(f"unknown detector(s) {bad}: expected from {', '.join(_REGISTRY)}")
    return names


def fit_detectors(names: Iterable[str], z_train: Any, seed: int = 0) -> dict[str, tuple]:
    """``{name: (scaler, fitted detector, fit seconds)}`` on clean training samples z_train
    (n, 2H): a StandardScaler fitted on z_train, then each detector (PyOD's defaults) on the
    scaled samples, every :data:`RANDOMISED` one with ``random_state=seed``."""
    names = check_names(names)
    scaler = StandardScaler().fit(z_train)
    x = scaler.transform(z_train)
    out = {}
    for name in names:
        t0 = time.perf_counter()
        seeded = {"random_state": seed} if _REGISTRY[name].randomised else {}
        out[name] = (scaler, make(name, **seeded).fit(x), time.perf_counter() - t0)
    return out
