"""Real needles simulated finely: what (6) and (8) are checked against.

A needle of value ``spec["value"]`` on ``[tau, tau + lambda]`` over the nominal control
``spec["nominal"]``, from ``spec["x0"]``; its cost by a fine RK4 rollout.
"""

import jax
import jax.numpy as jnp
import numpy as np

from asap.prediction import rollout_cost

_NEEDLE_COSTS = {}


def needle_costs(system, cost, spec, tau, lambdas, horizon, fine=1e-4):
    """J(0) and J(lambda) of the real needle on [tau, tau + lambda], by a fine RK4 rollout."""
    steps = int(round(horizon / fine))
    key = (id(system), id(cost), steps)
    if key not in _NEEDLE_COSTS:
        theta = jnp.asarray(system.params)
        k = jnp.arange(steps)

        def J(x0, u1, v, k_tau, n):
            on = (k >= k_tau) & (k < k_tau + n)
            controls = jnp.where(on[:, None], v[None, :], u1[None, :])
            return rollout_cost(system, cost, theta, 0.0, x0, controls, fine)

        _NEEDLE_COSTS[key] = jax.jit(jax.vmap(J, in_axes=(None, None, None, 0, 0)))
    counts = np.array([0] + [int(round(lam / fine)) for lam in lambdas])
    starts = np.full(counts.shape, int(round(tau / fine)))
    starts = np.broadcast_to(starts, counts.shape)
    Js = _NEEDLE_COSTS[key](
        jnp.asarray(spec["x0"], dtype=float),
        jnp.asarray(spec["nominal"], dtype=float),
        jnp.asarray(spec["value"], dtype=float),
        jnp.asarray(starts),
        jnp.asarray(counts),
    )
    Js = np.asarray(Js)
    return float(Js[0]), Js[1:], counts[1:] * fine


def fit_local_model(system, cost, spec, tau, horizon):
    """Fit J(lambda) - J(0) = a lambda + b lambda^2 / 2 + c lambda^3 on small needles."""
    lambdas = np.arange(1, 13) * 4e-4
    J0, Js, lams = needle_costs(system, cost, spec, tau, lambdas, horizon)
    design = np.stack([lams, 0.5 * lams**2, lams**3], axis=1)
    coef, *_ = np.linalg.lstsq(design, Js - J0, rcond=None)
    return coef[0], coef[1]
