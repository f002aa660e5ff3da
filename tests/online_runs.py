"""An online estimator fed a recorded run: what the estimation tests share."""

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.cache
def _online_runner(est):
    """One compiled scan per estimator, reused across tests with data of one shape."""

    def body(s, xu):
        s = est.update(s, xu[0], xu[1])
        return s, (s, est.estimate(s))

    return jax.jit(lambda s, x, u: jax.lax.scan(body, s, (x, u))[1])


def run_online(est, theta0, xs, inputs):
    """Feed ``x_k`` with ``u_prev = u_{k-1}`` (``u_0`` at the first, ignored) to ``est``;
    returns the stacked states and the estimates ``(K, p)``."""
    u_prev = np.concatenate([inputs[:1], inputs])[: len(xs)]
    states, estimates = _online_runner(est)(est.init(theta0), jnp.asarray(xs), jnp.asarray(u_prev))
    return states, np.asarray(estimates)
