"""Gradients of a surrogate Section V loss through CARE, gains and rollout, against central
finite differences on log-weights (D13: wide steps)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jglocal
from jglocal import regulation as reg
from jglocal.params import Weights

# theta = [log diag Q_odd (4), log diag Q_even (4), log R_odd, log R_even,
#          log r_g1, log r_g2, log r_pg1, log r_pg2]
NAMES = [f"logQ_odd[{k}]" for k in range(4)] + [f"logQ_even[{k}]" for k in range(4)] + [
    "logR_odd", "logR_even", "log r_g1", "log r_g2", "log r_pg1", "log r_pg2",
]


def weights_from_theta(theta):
    q_odd, q_even = jnp.exp(theta[:4]), jnp.exp(theta[4:8])
    Q = jnp.stack([jnp.diag(q_odd), jnp.diag(q_even)] * 2)  # wheels 1..4: odd, even, odd, even
    R = jnp.stack([jnp.exp(theta[8]), jnp.exp(theta[9])] * 2).reshape(4, 1, 1)
    r = jnp.exp(theta[10:])
    return Weights(Q=Q, R=R, r_g1=r[0], r_g2=r[1], r_pg1=r[2], r_pg2=r[3])


def theta_of(name):
    w = jglocal.paper_weights(name)
    q_odd, q_even = np.diag(w.Q[0]), np.diag(w.Q[1])
    # numpy: the stencil arithmetic below stays on the host (each eager jnp operation would
    # compile a small kernel of its own); the jitted functions take numpy arguments.
    return np.concatenate([
        np.log(q_odd), np.log(q_even), np.log([w.R[0, 0, 0], w.R[1, 0, 0]]),
        np.log([w.r_g1, w.r_g2, w.r_pg1, w.r_pg2]),
    ])


def five_point(f, theta, h):
    grads = []
    for k in range(theta.shape[0]):
        e = np.zeros_like(theta)
        e[k] = h
        grads.append((-float(f(theta + 2 * e)) + 8 * float(f(theta + e))
                      - 8 * float(f(theta - e)) + float(f(theta - 2 * e))) / (12 * h))
    return np.array(grads)


@pytest.fixture(scope="module")
def compiled():
    """``(jit(loss), jit(value_and_grad(loss)))`` of the surrogate Sec. V loss on the quick
    grid, compiled once for both tests: each compilation costs seconds, each call
    milliseconds (the 56 finite-difference calls take ~0.1 s in all; vmapping them would add
    a compilation of ~10 s)."""
    plant = jglocal.default_plant()

    def loss(th):
        return reg.loss(plant, weights_from_theta(th), reg.QUICK_GRID, temperature=0.05)

    return jax.jit(loss), jax.jit(jax.value_and_grad(loss))


@pytest.mark.parametrize("start", ["fig5"])
def test_surrogate_loss_gradient_matches_finite_differences(compiled, start):
    loss, value_and_grad = compiled
    # Perturb the paper's weights so that no symmetry makes a gradient entry vanish.
    theta = theta_of(start) + np.random.default_rng(0).normal(0.0, 0.3, size=14)
    value, grad = value_and_grad(theta)
    # Wide steps on log weights (D13), but not 1e-2 here: the algebraic clip of D9 gives this
    # loss larger fifth derivatives, and the stencil's truncation at 1e-2 reached 1.5e-4
    # relative (5e-3: 2.8e-5; 1e-3: 7e-8, the forward noise still below it).
    fd = five_point(loss, theta, h=5e-3)
    assert np.isfinite(value) and np.all(np.isfinite(grad))
    scale = np.max(np.abs(fd))
    err = np.abs(np.asarray(grad) - fd)
    worst = int(np.argmax(err))
    assert np.max(err) <= 1e-4 * scale + 1e-6, (NAMES[worst], grad[worst], fd[worst])
    # Every class of weight matters for this loss: the gradient sees the global weights too.
    assert np.all(np.abs(fd[10:]) > 1e-8 * scale)


def test_gradient_is_exactly_reverse_of_forward_sensitivity(compiled):
    # A directional derivative from the VJP equals a central difference along that direction.
    f, value_and_grad = compiled
    theta = theta_of("fig4")
    direction = np.random.default_rng(1).normal(size=14)
    direction = direction / np.linalg.norm(direction)
    _, g = value_and_grad(theta)  # the gradient of jax.grad, with the value alongside
    h = 1e-2
    fd = (-f(theta + 2 * h * direction) + 8 * f(theta + h * direction)
          - 8 * f(theta - h * direction) + f(theta - 2 * h * direction)) / (12 * h)
    np.testing.assert_allclose(float(np.asarray(g) @ direction), float(fd), rtol=1e-4)
