"""Hand-written gradients (GELU, softmax, LayerNorm) match autodiff of the plain formulas."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from tacmae_jax.models import ops


def _x(shape, seed=0, scale=3.0):
    return scale * jax.random.normal(jax.random.key(seed), shape, jnp.float32)


def test_gelu_values_and_gradient_match_jax():
    x = _x((64, 48))
    chex.assert_trees_all_close(ops.gelu(x), jax.nn.gelu(x, approximate=False), atol=1e-6)
    f = lambda fn: jax.grad(lambda v: jnp.sum(jnp.sin(v) * fn(v)))(x)
    chex.assert_trees_all_close(f(ops.gelu), f(lambda v: jax.nn.gelu(v, False)), atol=1e-5)


def test_softmax_gradient_matches_jax():
    x = _x((4, 7, 9))
    w = _x((4, 7, 9), seed=1)
    f = lambda fn: jax.grad(lambda v: jnp.sum(w * fn(v)))(x)
    chex.assert_trees_all_close(ops.softmax(x), jax.nn.softmax(x, axis=-1), atol=1e-6)
    chex.assert_trees_all_close(f(ops.softmax), f(lambda v: jax.nn.softmax(v, -1)), atol=1e-5)


def test_layer_norm_matches_flax_with_gradients_under_vmap():
    x = _x((3, 5, 16)) + 1.0
    scale, bias = 1.0 + _x((16,), 2, 0.1), _x((16,), 3, 0.1)
    w = _x((3, 5, 16), seed=4)
    ln = nn.LayerNorm(epsilon=1e-6)
    params = {"params": {"scale": scale, "bias": bias}}

    def ours(x, s, b):
        return jnp.sum(w * jax.vmap(lambda xi: ops.layer_norm(xi, s, b, 1e-6))(x))

    def ref(x, s, b):
        return jnp.sum(w * ln.apply({"params": {"scale": s, "bias": b}}, x))

    np.testing.assert_allclose(ops.layer_norm(x, scale, bias, 1e-6), ln.apply(params, x), atol=1e-5)
    g_ours = jax.grad(ours, argnums=(0, 1, 2))(x, scale, bias)
    g_ref = jax.grad(ref, argnums=(0, 1, 2))(x, scale, bias)
    chex.assert_trees_all_close(g_ours, g_ref, atol=1e-4)
