import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import envs
from jaxguard import policy as policy_lib


@pytest.fixture(scope="module")
def pol(tmp_path_factory):
    path = tmp_path_factory.mktemp("pol") / "p.msgpack"
    params = policy_lib.init_params(jax.random.PRNGKey(1))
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


def test_save_load_identical_actions(pol, tmp_path):
    p, _, path = pol
    obs = jax.random.uniform(jax.random.PRNGKey(2), (64, 5, 4), minval=-1, maxval=1)
    again = jaxguard.load_policy(path)
    np.testing.assert_array_equal(np.asarray(p.act(obs)), np.asarray(again.act(obs)))
    np.testing.assert_array_equal(np.asarray(p.logits(obs)), np.asarray(again.logits(obs)))
    assert json.loads(path.with_suffix(".json").read_text())["note"] == "test"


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
    policy_lib.save_policy(small, policy_lib.init_params(jax.random.PRNGKey(0), 64), {})
    with pytest.raises(ValueError, match="corrupt or not a jaxguard policy"):
        jaxguard.load_policy(small)


def test_shipped_policy_loads_and_drives():
    p = jaxguard.load_policy()
    assert p.hidden(jnp.zeros((2, 5, 4))).shape == (2, 512)
    assert p.env_config["id"] == "highway-fast-v0"
    assert p.env_config["config"]["duration"] == 40
    assert "ppo" in p.config
