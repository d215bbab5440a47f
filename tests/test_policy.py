import functools
import json

import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import envs
from jaxguard import policy as policy_lib


def _randomised(params, seed):
    """``params`` (arrays, or only their shapes) with every weight and bias drawn at random (a
    fresh init's biases are all zero, so a dropped or swapped bias would go unseen), weights
    scaled by 1/sqrt(fan-in); drawn in one jitted call (eagerly, each draw compiled its own
    ops)."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    shapes = [tuple(a.shape) for a in leaves]

    def draw(key):
        keys = jax.random.split(key, len(shapes))
        return [jax.random.normal(k, s) / (np.sqrt(s[0]) if len(s) == 2 else 2.0)
                for k, s in zip(keys, shapes, strict=True)]

    return jax.tree_util.tree_unflatten(tree, jax.jit(draw)(jax.random.PRNGKey(seed)))


@pytest.fixture(scope="module")
def pol(tmp_path_factory):
    path = tmp_path_factory.mktemp("pol") / "p.msgpack"
    # the networks' tree and shapes (every value is drawn anew)
    params = _randomised(jax.eval_shape(policy_lib.init_params, jax.random.PRNGKey(1)), 3)
    policy_lib.save_policy(path, params, {"note": "test"})
    return jaxguard.load_policy(path), params, path


def test_views_and_shapes(pol):
    p, params, _ = pol
    obs = jax.random.uniform(jax.random.PRNGKey(0), (7, 5, 4), minval=-1, maxval=1)
    assert p.logits(obs).shape == (7, 5)
    assert p.act(obs).shape == (7,) and p.act(obs).dtype == jnp.int32
    h = p.hidden(obs)
    assert h.shape == (7, 512)
    assert float(jnp.abs(h).max()) <= 1.0  # post-tanh activations
    assert p.logits(obs[0]).shape == (5,)
    assert p.hidden(obs.reshape(7, 1, 5, 4)).shape == (7, 1, 512)
    # z2 is what the logits layer reads: logits = z2 @ W + b.
    w = params["actor"]["logits"]
    np.testing.assert_allclose(np.asarray(h[:, 256:] @ w["kernel"] + w["bias"]),
                               np.asarray(p.logits(obs)), rtol=1e-5, atol=1e-6)
    assert p.env_config == envs.env_config()


def test_jax_traceable(pol):
    p, _, _ = pol
    obs = jnp.zeros((3, 5, 4))
    g = jax.grad(lambda x: p.logits(x)[:, 0].sum())(obs)
    assert g.shape == obs.shape and bool(jnp.any(g != 0))
    np.testing.assert_array_equal(np.asarray(jax.jit(p.act)(obs)), np.asarray(p.act(obs)))


def test_load_gives_back_the_saved_parameters(pol):
    """The loaded policy holds exactly the parameters that were saved (every leaf, by name),
    and computes the paper's networks from them: an independent NumPy forward pass of the
    saved parameters gives its z1 ‖ z2, logits, actions and value."""
    p, params, path = pol
    saved = flax.traverse_util.flatten_dict(params)
    loaded = flax.traverse_util.flatten_dict(p.params)
    assert set(loaded) == set(saved)
    for k, v in saved.items():
        np.testing.assert_array_equal(np.asarray(loaded[k]), np.asarray(v), err_msg=str(k))
    obs = np.asarray(jax.random.uniform(jax.random.PRNGKey(2), (64, 5, 4), minval=-1, maxval=1))
    np_params = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)

    def mlp(layers, x):
        zs = []
        for w in layers[:-1]:
            x = np.tanh(x @ w["kernel"] + w["bias"])
            zs.append(x)
        return x @ layers[-1]["kernel"] + layers[-1]["bias"], zs

    a, c = np_params["actor"], np_params["critic"]
    logits, zs = mlp([a["dense1"], a["dense2"], a["logits"]], obs.reshape(64, 20))
    value, _ = mlp([c["Dense_0"], c["Dense_1"], c["Dense_2"]], obs.reshape(64, 20))
    np.testing.assert_allclose(np.asarray(p.hidden(obs)), np.concatenate(zs, 1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(p.logits(obs)), logits, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(p.act(obs)), logits.argmax(1))
    np.testing.assert_allclose(np.asarray(p.value(obs)), value[:, 0], rtol=1e-4, atol=1e-5)
    assert json.loads(path.with_suffix(".json").read_text())["note"] == "test"
    assert p.config["note"] == "test"


def test_wrong_observation_shape(pol):
    p, _, _ = pol
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 5, 4\), got \(3, 20\)"):
        p.logits(jnp.zeros((3, 20)))
    with pytest.raises(ValueError, match=r"got \(5, 5\)"):
        p.act(jnp.zeros((5, 5)))


def test_missing_and_corrupt_checkpoints(pol, tmp_path):
    _, _params, path = pol
    with pytest.raises(FileNotFoundError, match="nope.msgpack"):
        jaxguard.load_policy(tmp_path / "nope.msgpack")
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00garbage")
    bad.with_suffix(".json").write_text(path.with_suffix(".json").read_text())
    with pytest.raises(ValueError, match="corrupt"):
        jaxguard.load_policy(bad)
    bad.with_suffix(".json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        jaxguard.load_policy(bad)
    # Right format, wrong network: a 64-unit actor in a file whose config says 256.
    small = tmp_path / "small.msgpack"
    shapes = jax.eval_shape(functools.partial(policy_lib.init_params, hidden=64),
                            jax.random.PRNGKey(0))  # the values do not matter, the shapes do
    policy_lib.save_policy(small, jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype),
                                                         shapes), {})
    with pytest.raises(ValueError, match="corrupt or not a jaxguard policy"):
        jaxguard.load_policy(small)


def test_shipped_policy_loads_and_drives():
    p = jaxguard.load_policy()
    assert p.hidden(jnp.zeros((2, 5, 4))).shape == (2, 512)
    assert p.env_config["id"] == "highway-fast-v0"
    assert p.env_config["config"]["duration"] == 40
    assert "ppo" in p.config
