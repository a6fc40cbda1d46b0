"""``jglocal._xla.materialize`` (docs/design.md#D13 "XLA CPU recomputes fused producers",
D14 "The upper layer's command, computed once"): the same values and derivatives as its
input, and a conditional in the compiled program, which is what keeps XLA from fusing the
producer into its consumers; under ``vmap`` only while the predicate is not batched."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import _xla  # noqa: E402


def producer(x, t):
    """An elementwise chain with many consumers (each entry is read n times by the outer
    product), the pattern XLA CPU fuses and recomputes."""
    y = jnp.exp(jnp.sin(x) * 3.0) + jnp.log1p(x * x)
    z = _xla.materialize({"y": y, "s": jnp.sum(y)}, t)
    return z["y"][:, None] * z["y"][None, :] / z["s"]


def plain(x, t):
    y = jnp.exp(jnp.sin(x) * 3.0) + jnp.log1p(x * x)
    return y[:, None] * y[None, :] / jnp.sum(y)


X = jnp.asarray(np.random.default_rng(0).standard_normal((3, 6)))


def test_values_and_gradients_are_the_inputs():
    f, g = jax.jit(jax.vmap(producer, (0, None))), jax.jit(jax.vmap(plain, (0, None)))
    t = jnp.asarray(0.25)
    # two programs fused differently may round differently (1 ulp on jax 0.7's XLA)
    np.testing.assert_allclose(f(X, t), g(X, t), rtol=1e-15, atol=0)
    # a NaN predicate takes the other branch, which multiplies by one: the same bits
    np.testing.assert_array_equal(f(X, jnp.asarray(np.nan)), f(X, t))
    tree = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2)),)}
    same = _xla.materialize(tree, t)
    assert jax.tree.structure(same) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(a, b)

    def loss(fun):
        return lambda x: jnp.sum(jnp.sin(jax.vmap(fun, (0, None))(x, t)))

    np.testing.assert_allclose(jax.grad(loss(producer))(X), jax.grad(loss(plain))(X),
                               rtol=1e-14, atol=0)
    tangent = jnp.ones_like(X)
    np.testing.assert_allclose(jax.jvp(loss(producer), (X,), (tangent,))[1],
                               jax.jvp(loss(plain), (X,), (tangent,))[1], rtol=1e-14)


def test_the_compiled_program_keeps_a_conditional_unless_the_predicate_is_batched():
    def conditionals(in_axes, t):
        return jax.jit(jax.vmap(producer, in_axes)).lower(X, t).compile().as_text().count(
            "conditional(")

    assert conditionals((0, None), jnp.asarray(0.0)) == 1
    # batched, the conditional becomes a select and fuses: the same values, no saving
    assert conditionals((0, 0), jnp.zeros(3)) == 0
    np.testing.assert_allclose(jax.vmap(producer, (0, 0))(X, jnp.zeros(3)),
                               jax.vmap(plain, (0, None))(X, 0.0), rtol=1e-15, atol=0)
