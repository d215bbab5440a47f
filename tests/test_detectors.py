"""jaxguard.detectors against PyOD 3.6.7 (a test-only reference), plus the estimator contract.

Exact parity runs under x64 (PyOD computes in float64); float32, the default, is checked by rank.
PyOD is imported plainly: the test command installs it, so a missing reference fails the suite.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pyod.models.abod import ABOD
from pyod.models.cblof import CBLOF
from pyod.models.feature_bagging import FeatureBagging
from pyod.models.hbos import HBOS
from pyod.models.iforest import IForest
from pyod.models.knn import KNN
from pyod.models.lof import LOF
from pyod.models.mcd import MCD
from pyod.models.ocsvm import OCSVM
from pyod.models.pca import PCA
from scipy import linalg, stats
from sklearn.base import clone
from sklearn.ensemble import IsolationForest
from sklearn.exceptions import NotFittedError
from sklearn.metrics import roc_auc_score

from jaxguard import detectors as D
from jaxguard import metrics

DETERMINISTIC = ("ABOD", "HBOS", "KNN", "AvgKNN", "LOF", "MCD", "OCSVM", "PCA")
# Exact given PyOD's fitted pieces (from_fitted); MCD, also randomised, is exact by seed alone.
FROM_PIECES = ("CBLOF", "FeatureBagging", "IForest")


def pyod_make(name, seed=0):
    return {
        "ABOD": ABOD, "HBOS": HBOS, "KNN": KNN, "LOF": LOF, "OCSVM": OCSVM, "PCA": PCA,
        "AvgKNN": lambda: KNN(method="mean"),
        "MCD": lambda: MCD(random_state=seed),
        "CBLOF": lambda: CBLOF(random_state=seed),
        "FeatureBagging": lambda: FeatureBagging(random_state=seed),
        "IForest": lambda: IForest(random_state=seed),
    }[name]()


@pytest.fixture
def x64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


def make_data(n, p, seed=0, n_test=300):
    """Clean Gaussian training data with a few outliers; test set = clean + 10 % inflated."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, p))
    X[: n // 30] += 4.0
    T = rng.normal(size=(n_test, p))
    T[: n_test // 10] *= 2.5
    return X, T


DATA = {"full": (300, 10), "wide": (200, 256)}  # n > p, and the paper's n <= p regime
_cache: dict = {}


def fitted_pyod(name, case):
    key = (name, case)
    if key not in _cache:
        X, T = make_data(*DATA[case])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = pyod_make(name).fit(X)
        _cache[key] = (X, T, ref, ref.decision_scores_, ref.decision_function(T))
    return _cache[key]


def assert_close(ours, ref, rtol=1e-6, err_msg=""):
    # atol relative to the scale: IForest / OCSVM scores cross zero.
    np.testing.assert_allclose(ours, ref, rtol=rtol, atol=rtol * np.max(np.abs(ref)),
                               err_msg=err_msg)


# --------------------------------------------------------------------------- PyOD parity


# PyOD's MCD takes ~1 min at 200 x 256 (the wide case): test_mcd_closed_form_* cover it there
CASES = [(n, c) for n in DETERMINISTIC for c in DATA if (n, c) != ("MCD", "wide")]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "case"), CASES)
def test_deterministic_match_pyod_x64(x64, name, case):
    X, T, ref, fit_ref, test_ref = fitted_pyod(name, case)
    det = D.make(name).fit(X)
    assert det.decision_scores_.dtype == np.float64
    if name == "PCA" and case == "wide":
        # The null component (λ ≈ 1e-34) is whichever null vector LAPACK returns, so only the
        # well-defined components are compared exactly; the total is compared by rank.
        k = X.shape[0] - 1
        np.testing.assert_allclose(det.components_[:k], ref.components_[:k], atol=1e-8)
        np.testing.assert_allclose(det.w_components_[:k], ref.w_components_[:k], rtol=1e-8)
        Z = ref.scaler_.transform(T)
        part_ref = np.sum(
            linalg.norm(Z[:, None, :] - ref.components_[None, :k], axis=-1) / ref.w_components_[:k], 1
        )
        st = det.state_
        part = D.PCA._pure({**st, "components": st["components"][:k], "w": st["w"][:k]}, jnp.asarray(T))
        assert_close(np.asarray(part), part_ref)
        assert stats.spearmanr(det.decision_scores_, fit_ref)[0] > 0.999
        assert stats.spearmanr(det.decision_function(T), test_ref)[0] > 0.98
        return
    assert_close(det.decision_scores_, fit_ref)
    assert_close(det.decision_function(T), test_ref)
    assert det.threshold_ == pytest.approx(ref.threshold_, rel=1e-6, abs=1e-6 * abs(fit_ref).max())
    np.testing.assert_array_equal(det.labels_, ref.labels_)
    if name == "HBOS":
        np.testing.assert_allclose(det.hist_, ref.hist_, rtol=1e-12)
        np.testing.assert_allclose(det.bin_edges_, ref.bin_edges_, rtol=1e-12)


def test_hbos_edge_rules_match_pyod(x64):
    # A constant feature (a dead unit) and values on bin edges and just outside the range.
    rng = np.random.default_rng(9)
    X = rng.normal(size=(100, 4))
    X[:, 1] = 0.0
    X[:, 2] = np.round(X[:, 2] * 2) / 2  # many values exactly on edges
    lo, hi = X.min(0), X.max(0)
    w = (hi - lo) / 10
    T = np.vstack([lo - 0.4 * w, lo - 0.6 * w, hi + 0.4 * w, hi + 0.6 * w, X[:5], np.full(4, 3.0)])
    ref = HBOS().fit(X)
    det = D.make("HBOS").fit(X)
    assert_close(det.decision_scores_, ref.decision_scores_, rtol=1e-12)
    assert_close(det.decision_function(T), ref.decision_function(T), rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "case"), CASES)
def test_deterministic_float32_ranks(name, case):
    X, T, _ref, fit_ref, test_ref = fitted_pyod(name, case)
    det = D.make(name).fit(X)
    assert det.dtype_ == jnp.float32
    test_min = 0.98 if (name == "PCA" and case == "wide") else 0.999  # see the x64 test
    assert stats.spearmanr(det.decision_scores_, fit_ref)[0] >= 0.999
    assert stats.spearmanr(det.decision_function(T), test_ref)[0] >= test_min


def _closed_form_mcd(X):
    mu = X.mean(0)
    S = (X - mu).T @ (X - mu) / len(X)
    P = linalg.pinvh(D.mcd_consistency_factor(X.shape[1]) * S)
    return lambda Y: np.einsum("ij,jk,ik->i", Y - mu, P, Y - mu)


def test_mcd_closed_form_matches_pyod_small_wide(x64):
    X, T = make_data(60, 80, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = MCD(random_state=0).fit(X)
    det = D.make("MCD").fit(X)
    assert det.closed_form_
    assert_close(det.decision_scores_, ref.decision_scores_)
    assert_close(det.decision_function(T), ref.decision_function(T))
    # p >= n − 1: every training point sits at (n − 1) / c (the hat matrix of centred data).
    np.testing.assert_allclose(det.decision_scores_, 59 / D.mcd_consistency_factor(80), rtol=1e-8)


def test_mcd_closed_form_wide(x64):
    assert D.mcd_consistency_factor(512) == pytest.approx(1.003914, abs=1e-6)
    X, T = make_data(*DATA["wide"])
    det = D.make("MCD").fit(X)
    ref = _closed_form_mcd(X)
    assert_close(det.decision_scores_, ref(X))
    assert_close(det.decision_function(T), ref(T))


def test_mcd_closed_form_float32():
    X, T = make_data(*DATA["wide"])
    det = D.make("MCD").fit(X)
    ref = _closed_form_mcd(X)
    np.testing.assert_allclose(det.decision_scores_, ref(X), rtol=1e-3)
    assert stats.spearmanr(det.decision_function(T), ref(T))[0] >= 0.999


@pytest.mark.slow
@pytest.mark.parametrize("case", list(DATA))
def test_randomised_exact_given_pyod_pieces(x64, case):
    X, T = make_data(*DATA[case])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cb, fb, ifo = CBLOF(random_state=1).fit(X), FeatureBagging(random_state=1).fit(X), IForest(random_state=1).fit(X)
    ours = {
        "CBLOF": D.CBLOF.from_fitted(X, cb.cluster_centers_, cb.cluster_labels_),
        "FeatureBagging": D.FeatureBagging.from_fitted(X, fb.estimators_features_),
        "IForest": D.IForest.from_fitted(X, ifo.detector_),
    }
    for name, ref in zip(FROM_PIECES, (cb, fb, ifo), strict=True):
        assert_close(ours[name].decision_scores_, ref.decision_scores_, err_msg=name)
        assert_close(ours[name].decision_function(T), ref.decision_function(T), err_msg=name)
    # Drawing the pieces ourselves with the same seed reproduces PyOD's (same RNG calls): as
    # many subsets as PyOD's estimators (10), each the same features in the same order.
    subsets = D.feature_bagging_subsets(X.shape[1], random_state=1)
    assert len(subsets) == len(fb.estimators_features_) == fb.n_estimators == 10
    for i, (a, b) in enumerate(zip(subsets, fb.estimators_features_, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"subset {i}")
    for name, ref in zip(FROM_PIECES, (cb, fb, ifo), strict=True):
        assert_close(D.make(name, random_state=1).fit(X).decision_function(T),
                     ref.decision_function(T), err_msg=name)


@pytest.mark.slow
def test_randomised_auc_matches_pyod_across_seeds():
    rng = np.random.default_rng(5)
    p = 32
    X = rng.normal(size=(400, p))
    T = np.vstack([rng.normal(size=(300, p)), rng.normal(size=(300, p)) + 0.35])
    y = np.r_[np.zeros(300), np.ones(300)]
    for name in FROM_PIECES:
        a_ours, a_ref = [], []
        for seed in (10, 11, 12):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                a_ref.append(roc_auc_score(y, pyod_make(name, seed).fit(X).decision_function(T)))
            a_ours.append(roc_auc_score(y, D.make(name, random_state=seed + 100).fit(X).decision_function(T)))
        se = np.sqrt(np.var(a_ours, ddof=1) / 3 + np.var(a_ref, ddof=1) / 3)
        assert abs(np.mean(a_ours) - np.mean(a_ref)) <= max(0.02, 3 * se), (name, a_ours, a_ref)


# --------------------------------------------------------------------------- thresholds


def test_threshold_at_fpr_gives_the_rate():
    rng = np.random.default_rng(1)
    p = 16
    det = D.make("KNN").fit(rng.normal(size=(500, p)))
    thr = D.threshold_at_fpr(det.decision_function(rng.normal(size=(2000, p))), 0.1)
    m = 20000
    k = int(np.sum(det.decision_function(rng.normal(size=(m, p))) > thr))
    # the threshold itself is estimated from 2000 scores: widen the binomial interval for that.
    lo, hi = metrics.wilson_interval(k, m)
    half = 1.96 * np.sqrt(0.1 * 0.9 * (1 / m + 1 / 2000))
    assert abs(k / m - 0.1) <= half, (k / m, lo, hi)
    assert D.threshold_at_fpr([0.0, 1.0, 2.0, 3.0, 4.0], 0.25) == pytest.approx(3.0)
    for bad in (0.0, 1.0, -0.1, 1.5, "0.1"):
        with pytest.raises(ValueError, match="fpr must be"):
            D.threshold_at_fpr([1.0, 2.0], bad)
    with pytest.raises(ValueError, match="non-empty 1-D"):
        D.threshold_at_fpr(np.zeros((2, 2)), 0.1)


# --------------------------------------------------------------------------- contract


def test_names_and_make():
    assert D.NAMES == (
        "ABOD", "CBLOF", "FeatureBagging", "HBOS", "IForest", "KNN", "AvgKNN", "LOF", "MCD", "OCSVM", "PCA",
    )
    assert set(D.DIFFERENTIABLE) <= set(D.NAMES)
    assert {"KNN", "AvgKNN", "PCA", "MCD", "OCSVM"} <= set(D.DIFFERENTIABLE)
    with pytest.raises(ValueError, match=r"unknown detector 'knn'.*ABOD.*PCA"):
        D.make("knn")
    with pytest.raises(ValueError) as err:
        D.make("knn")
    assert all(n in str(err.value) for n in D.NAMES)
    with pytest.raises(ValueError, match=r"KNN has no hyper-parameter\(s\) \['k'\].*n_neighbors"):
        D.make("KNN", k=3)
    assert D.make("AvgKNN").get_params()["method"] == "mean"
    det = clone(D.make("LOF", n_neighbors=7))
    assert det.get_params()["n_neighbors"] == 7
    assert det.set_params(n_neighbors=9).n_neighbors == 9


def test_registry_is_derived_from_the_class_flags():
    classes = D.CLASSES
    assert tuple(c.name for c in classes) == D.NAMES
    assert all(type(D.make(c.name)) is c for c in classes)
    assert D.DIFFERENTIABLE == tuple(c.name for c in classes if c.differentiable)
    assert D.SURROGATE == tuple(c.name for c in classes if c.surrogate)
    assert D.RANDOMISED == tuple(c.name for c in classes if c.randomised)
    # the values other code and the reports rely on
    assert D.DIFFERENTIABLE == ("ABOD", "CBLOF", "FeatureBagging", "KNN", "AvgKNN", "LOF", "MCD",
                                "OCSVM", "PCA")
    assert D.SURROGATE == ("HBOS", "IForest")
    assert D.RANDOMISED == ("CBLOF", "FeatureBagging", "IForest", "MCD")
    for c in classes:  # each flag says what the class really offers
        assert c.randomised == ("random_state" in c._get_param_names()), c.name
        assert c.surrogate == callable(getattr(c, "surrogate_fn", None)), c.name
        assert not (c.differentiable and c.surrogate), c.name


@pytest.mark.slow
def test_fit_detectors_scales_and_seeds_every_randomised_detector():
    rng = np.random.default_rng(2)
    z = 2.0 * rng.normal(size=(80, 6)) + 3.0  # n > p + 1, so MCD's fit is random too
    T = 2.0 * rng.normal(size=(20, 6)) + 3.0
    a, b = D.fit_detectors(D.NAMES, z, seed=0), D.fit_detectors(D.NAMES, z, seed=1)
    assert list(a) == list(D.NAMES)
    for name in D.NAMES:
        scaler, det, seconds = a[name]
        np.testing.assert_allclose(scaler.mean_, z.mean(0))
        np.testing.assert_allclose(scaler.scale_, z.std(0))
        assert seconds >= 0 and det.n_features_in_ == 6
        x, t = scaler.transform(z), scaler.transform(T)
        seeded = {"random_state": 1} if name in D.RANDOMISED else {}
        np.testing.assert_array_equal(b[name][1].decision_function(t),
                                      D.make(name, **seeded).fit(x).decision_function(t))
        if name in D.RANDOMISED:
            assert (det.random_state, b[name][1].random_state) == (0, 1), name
            assert not np.allclose(det.decision_function(t), b[name][1].decision_function(t)), name
        else:
            np.testing.assert_array_equal(det.decision_function(t), b[name][1].decision_function(t))
    with pytest.raises(ValueError, match=r"unknown detector\(s\) \['knn'\]: expected from ABOD"):
        D.fit_detectors(["KNN", "knn"], z)
    with pytest.raises(ValueError, match=r"unknown detector\(s\) \['knn', 'pca'\]"):
        D.check_names(["knn", "MCD", "pca"])
    assert D.check_names(("MCD", "KNN")) == ["MCD", "KNN"]


class Centroid(D.Detector):
    """A toy detector written outside jaxguard: distance to the training mean."""

    differentiable = True
    _pure = staticmethod(lambda state, X: jnp.sqrt(jnp.sum((X - state["mean"]) ** 2, 1)))

    def __init__(self, contamination: float = 0.1):
        self.contamination = contamination

    def _fit(self, X):
        self.state_ = {"mean": self._to_jnp(X.mean(0))}
        self.decision_scores_ = self._score(self._to_jnp(X))


def test_register_a_detector_written_elsewhere():
    X = np.random.default_rng(0).normal(size=(50, 4))
    with pytest.raises(ValueError, match="unknown detector 'Centroid'"):
        D.make("Centroid")
    assert D.register(Centroid) is Centroid
    try:
        assert D.register(Centroid) is Centroid  # idempotent
        scaler, det, _ = D.fit_detectors(["KNN", "Centroid"], X, seed=3)["Centroid"]
        assert type(det) is Centroid and det.differentiable and "Centroid" not in D.NAMES
        np.testing.assert_allclose(det.decision_scores_,
                                   np.linalg.norm(scaler.transform(X), axis=1), rtol=1e-5)
        np.testing.assert_allclose(jax.jit(det.score_fn())(jnp.asarray(X[:3])),
                                   det.decision_function(X[:3]), rtol=1e-6)
        clash = type("KNN", (Centroid,), {})
        with pytest.raises(ValueError, match="detector name 'KNN' is taken"):
            D.register(clash)
    finally:
        D.unregister("Centroid")
    with pytest.raises(ValueError, match="unknown detector 'Centroid'"):
        D.make("Centroid")
    with pytest.raises(ValueError, match="not a registered extra"):
        D.unregister("KNN")
    with pytest.raises(TypeError, match="Detector subclass"):
        D.register(object)


def test_from_fitted_pieces_by_position_or_name():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(60, 6))
    subsets = [np.arange(3), np.arange(2, 6)]
    a = D.FeatureBagging.from_fitted(X, subsets, n_neighbors=7)
    b = D.FeatureBagging.from_fitted(X, feature_subsets=subsets, n_neighbors=7)
    np.testing.assert_array_equal(a.decision_scores_, b.decision_scores_)
    assert a.n_neighbors == 7 and len(a.estimators_features_) == 2
    with pytest.raises(TypeError, match=r"CBLOF.from_fitted\(X, cluster_centers, cluster_labels"):
        D.CBLOF.from_fitted(X, np.zeros((8, 6)))
    with pytest.raises(TypeError, match="KNN.from_fitted"):
        D.KNN.from_fitted(X, np.zeros(3))
    with pytest.raises(ValueError, match="forest was fitted on 6 features, X has 5"):
        D.IForest.from_fitted(X[:, :5], forest=IsolationForest(random_state=0).fit(X))


@pytest.mark.slow
@pytest.mark.parametrize("name", D.NAMES)
def test_errors_and_determinism(name):
    rng = np.random.default_rng(2)
    X, T = rng.normal(size=(40, 6)), rng.normal(size=(10, 6))
    det = D.make(name)
    with pytest.raises(NotFittedError):
        det.decision_function(T)
    with pytest.raises(ValueError, match="2-D"):
        det.fit(X[0])
    bad = X.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        det.fit(bad)
    assert det.fit(X) is det
    s = det.decision_function(T)
    assert s.shape == (10,) and np.isfinite(s).all()
    assert det.decision_scores_.shape == (40,)
    with pytest.raises(ValueError, match="5 features.*fitted on 6"):
        det.decision_function(T[:, :5])
    with pytest.raises(ValueError, match="2-D"):
        det.decision_function(T[0])
    np.testing.assert_array_equal(D.make(name).fit(X).decision_function(T), s)
    assert set(np.unique(det.predict(T))) <= {0, 1}


@pytest.mark.slow
def test_random_state_changes_random_detectors():
    rng = np.random.default_rng(4)
    X, T = rng.normal(size=(300, 20)), rng.normal(size=(50, 20))  # n > p + 1: MCD's C-steps
    for name in D.RANDOMISED:
        a = D.make(name, random_state=0).fit(X).decision_function(T)
        b = D.make(name, random_state=1).fit(X).decision_function(T)
        assert not np.allclose(a, b), name


def test_bad_hyper_parameters():
    X = np.random.default_rng(0).normal(size=(20, 4))
    with pytest.raises(ValueError, match="contamination"):
        D.make("KNN", contamination=0.7).fit(X)
    with pytest.raises(ValueError, match="method"):
        D.make("KNN", method="max").fit(X)
    with pytest.raises(ValueError, match="n_neighbors=5 needs more than 5"):
        D.make("KNN").fit(X[:5])
    with pytest.raises(ValueError, match="cluster centres"):
        D.CBLOF.from_fitted(X, np.zeros((8, 3)), np.zeros(20, int))
    with pytest.raises(ValueError, match="feature subset 0"):
        D.FeatureBagging.from_fitted(X, [np.array([0, 9])])


# --------------------------------------------------------------------------- gradients


@pytest.mark.slow
@pytest.mark.parametrize("name", D.DIFFERENTIABLE)
def test_score_fn_gradients_match_finite_differences(x64, name):
    rng = np.random.default_rng(7)
    X = rng.normal(size=(120, 8))
    T = rng.normal(size=(6, 8)) * 1.3
    det = D.make(name).fit(X)
    f = det.score_fn()
    np.testing.assert_allclose(np.asarray(jax.jit(f)(jnp.asarray(T))), det.decision_function(T), rtol=1e-12)
    # under jit: one program (op by op, the backward pass compiles dozens of small ones)
    g = np.asarray(jax.jit(jax.grad(lambda x: jnp.sum(f(x))))(jnp.asarray(T)))
    assert np.isfinite(g).all() and np.abs(g).max() > 0
    h = 1e-6
    for _ in range(3):
        v = rng.normal(size=T.shape)
        fd = (det.decision_function(T + h * v).sum() - det.decision_function(T - h * v).sum()) / (2 * h)
        assert np.sum(g * v) == pytest.approx(fd, rel=1e-5, abs=1e-9 * max(1.0, abs(fd)))


@pytest.mark.slow
@pytest.mark.parametrize("name", D.NAMES)
def test_every_score_fn_is_the_exact_score_under_jit(x64, name):
    rng = np.random.default_rng(7)
    X, T = rng.normal(size=(120, 8)), rng.normal(size=(6, 8)) * 1.3
    det = D.make(name).fit(X)
    f = det.score_fn()
    np.testing.assert_allclose(np.asarray(jax.jit(f)(jnp.asarray(T))), det.decision_function(T),
                               rtol=1e-12, atol=1e-12)
    if not det.differentiable:  # piecewise constant: traceable, but no gradient to follow
        g = jax.jit(jax.grad(lambda x: jnp.sum(f(x))))(jnp.asarray(T))
        assert not np.any(np.asarray(g))
    with pytest.raises(NotFittedError):
        D.make(name).score_fn()


@pytest.mark.slow
@pytest.mark.parametrize("name", D.SURROGATE)
def test_surrogates_tend_to_the_exact_score_and_differentiate(x64, name):
    """score_fn is the exact score; the smooth surrogate approaches it as the temperature
    falls, ranks like it, and its gradient matches finite differences (an attacker's handle)."""
    rng = np.random.default_rng(8)
    X = rng.normal(size=(300, 16))
    T = rng.normal(size=(40, 16)) * 0.9  # mostly inside the training range
    det = D.make(name).fit(X)
    exact = det.decision_function(T)
    np.testing.assert_allclose(np.asarray(jax.jit(det.score_fn())(jnp.asarray(T))), exact,
                               rtol=1e-12)
    inside = np.all((T > X.min(0)) & (T < X.max(0)), axis=1)  # HBOS's tolerance band aside
    errs = []
    for temp in (0.3, 0.03, 0.003):
        s = np.asarray(jax.jit(det.surrogate_fn(temp))(jnp.asarray(T)))
        errs.append(np.median(np.abs(s - exact)[inside]))
        if temp == 0.003:
            assert stats.spearmanr(s, exact)[0] > 0.99
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.02 * np.std(exact)
    f = jax.jit(det.surrogate_fn(0.1))
    # under jit: one program (op by op, the backward pass compiles dozens of small ones)
    g = np.asarray(jax.jit(jax.grad(lambda x: jnp.sum(f(x))))(jnp.asarray(T)))
    assert np.isfinite(g).all() and np.abs(g).max() > 0
    h = 1e-6
    for _ in range(3):
        v = rng.normal(size=T.shape)
        fd = (np.sum(f(jnp.asarray(T + h * v))) - np.sum(f(jnp.asarray(T - h * v)))) / (2 * h)
        assert np.sum(g * v) == pytest.approx(float(fd), rel=1e-5)
    with pytest.raises(ValueError, match="temperature"):
        det.surrogate_fn(0.0)
    assert not hasattr(D.make("KNN"), "surrogate_fn")
