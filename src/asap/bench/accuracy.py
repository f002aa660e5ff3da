"""The integration error a controller's prediction runs at.

SAC predicts with RK4 at its own step ``dt``; the reference is the same rollout on a
grid [`FINE_FACTOR`][asap.bench.accuracy.FINE_FACTOR] times finer, under the same controls, so that
the difference is the prediction's integration error alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asap.compilation import compile_lowered
from asap.cost import Cost
from asap.prediction import rollout
from asap.system import System

FINE_FACTOR = 64
"""The reference rollout's step is the controller's ``dt / FINE_FACTOR`` (RK4's error
then drops by about ``64^4 = 1.7e7``: the reference is exact for this purpose)."""


def prediction_accuracy(
    system: System,
    cost: Cost,
    theta,
    t0,
    x0,
    controls,
    dt: float,
    *,
    fine: int = FINE_FACTOR,
    position: Sequence[int] = (0, 1),
    compiler_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Integration error of the predicted trajectory over the horizon.

    The prediction is [`asap.prediction.rollout`][asap.prediction.rollout] with step ``dt`` under
    ``controls`` ``(N, m)`` (each held over its step), the reference the same rollout with step
    ``dt / fine`` (each control held over ``fine`` steps), compared on the coarse grid.
    Both are one program: one compilation, not two.

    Parameters
    ----------
    system:
        The model the controller predicts with.
    cost:
        Its cost (the predicted cost is compared too).
    theta:
        The parameters it predicts with.
    t0:
        Start time of the prediction.
    x0:
        Start state of the prediction.
    controls:
        ``(N, m)``: the controls it has committed, one per prediction step.
    dt:
        The controller's prediction step.
    fine:
        Reference steps per prediction step.
    position:
        Indices of the position states, for ``max_position_error_m``.
    compiler_options:
        XLA options of the program (default XLA's).

    Returns
    -------
    dict
        ``max_position_error_m`` (largest distance of the position states ``position``
        over the horizon), ``relative_state_error`` (``max_k |x_k - x*_k| /
        max_k |x*_k|``, Euclidean), ``relative_cost_error`` (of the predicted cost
        (3)), ``dt``, ``reference_dt``, ``horizon_steps``, ``t0``, ``reference``.
    """
    if not isinstance(fine, int | np.integer) or fine < 2:
        raise ValueError(f"fine must be an integer of at least 2, got {fine!r}")
    controls = jnp.asarray(controls)
    theta = jnp.asarray(theta)

    def both(th, t, x, us):
        coarse = rollout(system, cost, th, t, x, us, dt)
        return coarse, rollout(system, cost, th, t, x, jnp.repeat(us, fine, axis=0), dt / fine)

    lowered = jax.jit(both).lower(theta, t0, x0, controls)
    compiled = compile_lowered(lowered, dict(compiler_options or {}))
    (xs, J), (xf, Jf) = compiled(theta, t0, x0, controls)
    xs, xf = np.asarray(xs), np.asarray(xf)[::fine]
    err = xs - xf
    idx = list(position)
    scale = max(float(np.max(np.linalg.norm(xf, axis=1))), np.finfo(float).tiny)
    return {
        "max_position_error_m": float(np.max(np.linalg.norm(err[:, idx], axis=1))),
        "relative_state_error": float(np.max(np.linalg.norm(err, axis=1)) / scale),
        "relative_cost_error": float(abs(float(J) - float(Jf)) / max(abs(float(Jf)), 1e-300)),
        "dt": float(dt),
        "reference_dt": float(dt / fine),
        "horizon_steps": int(controls.shape[0]),
        "t0": float(t0),
        "reference": f"the same RK4 rollout at dt/{fine}",
    }
