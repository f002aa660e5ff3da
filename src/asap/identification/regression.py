"""Stage 1: least squares on filtered regressors, the start of the output-error fit.

The velocity equations are linear in the eleven lumps (36)-(38): ``vdot = phi(v, w)^T
theta``. On low-passed states, ``z = s/(s+a) v`` and ``phi_f = 1/(s+a) phi`` satisfy
``z = phi_f^T theta`` without derivatives of the data, and ``theta`` is solved in batch
over all runs. Noisy, filtered regressors bias that equation error, so the result only
starts the output-error fit (`asap.identification.output_error`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize, signal

from asap.identification.fish_data import RunBatch
from asap.identification.output_error import velocity_field
from asap.identification.structures import STRUCTURES, Structure
from asap.models.robotic_fish import LUMPED_NAMES, OMEGA_A_DATA


def _filter_first_order(y: np.ndarray, pole: float, dt: float, y0_steady: bool) -> np.ndarray:
    """``1/(s + pole)`` applied along axis 0 (bilinear), from rest or from steady state."""
    b, a = signal.bilinear([1.0], [1.0, pole], fs=1.0 / dt)
    if not y0_steady:
        return signal.lfilter(b, a, y, axis=0)
    zi = signal.lfilter_zi(b, a)
    shape = (1,) + (1,) * (y.ndim - 1)
    zi = zi.reshape((-1, *shape[1:])) * y[0][None]
    return signal.lfilter(b, a, y, axis=0, zi=zi)[0]


@jax.jit
def _regressors(v: jax.Array, w: jax.Array, omega_a: float) -> jax.Array:
    """``phi = d vdot / d theta`` at states ``v (R, N, 3)`` under inputs ``w (R, 2)``."""

    def one(vk, wk):
        return jax.jacfwd(lambda th: velocity_field(vk, wk, th, jnp.zeros(()), omega_a))(
            jnp.zeros(11)
        )

    return jax.vmap(jax.vmap(one, in_axes=(0, None)))(v, w)


def filtered_regression(
    batch: RunBatch, omega_a: float = OMEGA_A_DATA, pole: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The linear parameterisation (36)-(38) on low-passed states, stacked over runs.

    ``z = s/(s + pole) v`` (filter started at the run's first state, so no transient)
    and ``phi_f = 1/(s + pole) phi`` with ``phi = d vdot / d theta`` (exact: the model is
    linear in ``theta``), so that ``z_i = phi_f_i^T theta``.

    Parameters
    ----------
    batch:
        The runs; their low-passed velocities are used.
    omega_a:
        Flapping frequency (rad/s).
    pole:
        Filter pole ``a`` (rad/s).

    Returns
    -------
    z : numpy.ndarray
        ``(K, 3)`` over the ``K`` samples of all runs.
    phi_f : numpy.ndarray
        ``(K, 3, 11)``.
    """
    # one compiled call for all runs (padded), not one compilation per run length
    phi_all = np.asarray(_regressors(jnp.asarray(batch.lowpassed), jnp.asarray(batch.w), omega_a))
    zs, phis = [], []
    for i, run in enumerate(batch.runs):
        n = len(run.t)
        v = batch.lowpassed[i, :n]
        phis.append(_filter_first_order(phi_all[i, :n], pole, batch.dt, y0_steady=False))
        zs.append(v - pole * _filter_first_order(v, pole, batch.dt, y0_steady=True))
    return np.concatenate(zs), np.concatenate(phis)


def batch_least_squares(
    batch: RunBatch,
    structure: Structure | str = "paper",
    omega_a: float = OMEGA_A_DATA,
    pole: float = 1.0,
    sway_weight: float = 0.1,
) -> np.ndarray:
    """Filtered-regressor least-squares start ``q`` for ``structure``.

    ``"free"``: one linear least squares per equation of (36)-(38). Tied structures:
    with the sway lumps tied to the surge ones, (34) times ``theta11`` is linear in
    ``theta11..theta14`` too, so surge and sway are solved jointly, with bounds
    (``theta11 > 0``, drag and thrust non-negative). The yaw equation is solved alone
    with the sign of ``theta31`` that a positive ``J3`` allows, then mapped to
    ``m1/J3, c4/J3, KmmL2c/J3``. Extensions of the paper's structure start from their
    fallback values.

    Parameters
    ----------
    batch:
        The runs.
    structure:
        A [`Structure`][asap.identification.structures.Structure] or its name in
        `STRUCTURES`.
    omega_a:
        Flapping frequency (rad/s).
    pole:
        Pole of the regressor filters (rad/s), see
        [`filtered_regression`][asap.identification.regression.filtered_regression].
    sway_weight:
        Weight of the sway rows relative to the surge rows (each first normalised by
        its ``z`` spread). Sway's filtered signal is mostly tail-beat wobble and its two
        damping regressors ``v2 V``, ``v1 V beta`` are near-collinear, so at equal
        weight it drags the surge lumps to non-physical values.

    Returns
    -------
    numpy.ndarray
        The structure's free values, clipped into its bounds.
    """
    z, phi = filtered_regression(batch, omega_a, pole)
    st = STRUCTURES[structure] if isinstance(structure, str) else structure
    if st.size == len(LUMPED_NAMES):  # the free lumps
        return np.concatenate(
            [
                np.linalg.lstsq(phi[:, j, cols], z[:, j], rcond=None)[0]
                for j, cols in enumerate((slice(0, 4), slice(4, 8), slice(8, 11)))
            ]
        )
    # theta11 z2 + theta12 (v2 V)_f + theta13 (v1 V beta)_f - 3 theta14 (wa^2 w2)_f
    #   = -(v1 omega)_f ; phi's sway columns carry the signs of (34)
    a_sway = np.stack([z[:, 1], -phi[:, 1, 5], -phi[:, 1, 6], -3.0 * phi[:, 1, 7]], axis=1)
    b_sway = phi[:, 1, 4]
    s1 = np.std(z[:, 0]) + 1e-12
    s2 = (np.std(z[:, 1]) + 1e-12) / sway_weight
    lo = np.array([st.lower[0], 0.0, -np.inf, 0.0])
    hi = np.array([st.upper[0], np.inf, np.inf, np.inf])
    surge = optimize.lsq_linear(
        np.vstack([phi[:, 0, 0:4] / s1, a_sway / s2]),
        np.concatenate([z[:, 0] / s1, b_sway / s2]),
        bounds=(lo, hi),
    ).x
    r21 = float(surge[0])
    munk_positive = r21 < 1.0  # theta31 = (1 - m2/m1) m1/J3 with J3 > 0
    yaw = optimize.lsq_linear(
        phi[:, 2, 8:11],
        z[:, 2],
        bounds=(
            [0.0 if munk_positive else -np.inf, 0.0, 0.0],
            [np.inf if munk_positive else 0.0, np.inf, np.inf],
        ),
    ).x
    inv_j3 = abs(yaw[0] / (1.0 - r21)) if abs(1.0 - r21) > 1e-6 else 0.0
    # the Munk term's LS estimate is often 0 (a sign the data do not support): start
    # J3 from the fallback then, as m1/J3 = 0 is a boundary the fit cannot leave
    inv_j3 = inv_j3 if inv_j3 > 1e-3 * st.start[4] else st.start[4]
    q = np.array([r21, surge[1], surge[2], 12.0 * surge[3], inv_j3, yaw[1], 4.0 * yaw[2]])
    q = np.concatenate([q, st.start[7:]])  # extensions start from their fallback values
    return np.clip(q, st.lower, st.upper)
