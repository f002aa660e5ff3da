"""Online estimation on a discrete-time plant: ``x[k+1] = phi(x[k], u[k])^T theta_U + kappa``.

A plant known as a step function ([`DiscretePlant`][asap.simulation.plant.DiscretePlant]: a
simulator's update, a sampled model) is regressed on directly, one step at a time, with no
filters: for every row ``i`` that depends on an unknown parameter,

    x_i[k+1] = phi_i(x[k], u[k])^T theta_U + kappa_i(x[k], u[k]),

with ``phi_i = d step_i / d theta_U`` taken by automatic differentiation (exact, the step being
linear in ``theta_U``) and ``kappa_i`` the rest. The regression sample at ``t_k`` is
``z = x_rows[k] - kappa(x[k-1], u[k-1])`` against ``phi(x[k-1], u[k-1])``: it holds exactly,
where the continuous-time model (11) seen through the filters of
[`OnlineEstimator`][asap.estimation._online.OnlineEstimator] holds only to the filters' hold
error, which on a plant whose update is not the continuous model's flow leaves a bias.

[`DiscreteParameterisation`][asap.estimation._discrete.DiscreteParameterisation] derives the model
and checks its linearity, as
[`LinearParameterisation`][asap.estimation._parameterisation.LinearParameterisation] does for a
[`System`][asap.system.System]; [`DiscreteEstimator`][asap.estimation._discrete.DiscreteEstimator]
is an [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] on it, with the same RLS, state
and interface, so that [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] takes it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._linalg import all_finite, take
from asap._validation import as_positive
from asap.estimation._online import OnlineEstimator
from asap.estimation._parameterisation import LinearParameterisation
from asap.estimation._rls import DiscreteRLS
from asap.simulation.plant import DiscretePlant
from asap.system import System


class DiscreteParameterisation(LinearParameterisation):
    """Per-row linear parametric models of a step function,
    ``x_i[k+1] = phi_i(x[k], u[k])^T theta_U + kappa_i(x[k], u[k])``.

    The rows, the unknown parameters, the groups and their combination are chosen as for
    [`LinearParameterisation`][asap.estimation._parameterisation.LinearParameterisation], whose
    interface this has (``signals``, ``regressor``, ``groups``, ...); its ``system`` is the
    step map ``(x, u, theta) -> x[k+1]`` wrapped as a [`System`][asap.system.System] (its
    ``f`` is the next state, not a rate), and ``plant`` the discrete plant itself.

    Parameters
    ----------
    plant:
        The discrete plant, a step function of its parameters. The step must be linear in
        the unknown parameters; the known ones may enter in any way.
    rows:
        State components to regress on (names or indices). By default every component of
        the next state that depends on some unknown parameter.
    unknown:
        Parameters to estimate (names or indices), in the order of ``theta_U``. By
        default every parameter that enters some selected row.
    joint:
        ``False``: one estimator per row; ``True``: one over all rows.
    combine:
        ``"first"`` or ``"mean"``: how the per-row estimates of a parameter that enters
        several rows are combined.

    Raises
    ------
    TypeError
        If ``plant`` is not a [`DiscretePlant`][asap.simulation.plant.DiscretePlant].
    NotLinearInParametersError
        If the step is not linear in ``theta_U`` at the plant's sample states and inputs.
        A step ``x + ts f(x, u, theta)`` of a model linear in ``theta`` is; a step
        ``x + ts f`` with a clip or a saturation is too, piece by piece.
    """

    plant: DiscretePlant

    def __init__(
        self,
        plant: DiscretePlant,
        rows: Sequence[int | str] | int | str | None = None,
        unknown: Sequence[int | str] | int | str | None = None,
        joint: bool = False,
        combine: str = "first",
    ) -> None:
        if not isinstance(plant, DiscretePlant):
            raise TypeError(
                f"plant must be an asap.simulation.DiscretePlant, got {type(plant).__name__}"
            )
        if plant.n_params == 0:
            raise ValueError(f"the plant '{plant.name}' has no parameters to estimate")
        step_map = System(
            plant.advance, plant.n_states, plant.n_inputs, plant.params,
            state_names=plant.state_names, input_names=plant.input_names,
            param_names=plant.param_names, input_bounds=plant.input_bounds,
            sample_states=plant.default_sample_states(), name=plant.name, check=False,
        )
        super().__init__(step_map, rows=rows, unknown=unknown, joint=joint, combine=combine)
        object.__setattr__(self, "plant", plant)


class PreviousSample(NamedTuple):
    """What the one-step regression keeps between samples (a pytree).

    Attributes
    ----------
    x_prev:
        The last accepted measurement, ``(n_states,)``.
    primed:
        Whether it holds one: ``False`` before the first measurement and after a
        non-finite one (the next finite measurement primes it again).
    """

    x_prev: jax.Array
    primed: jax.Array


class OneStepRegression:
    """The regression samples of a step function: ``z = x_rows[k] - kappa(x[k-1], u[k-1])``
    and ``phi(x[k-1], u[k-1])``, with the interface of the regression filters
    ([`RegressionFilter`][asap.estimation._filters.RegressionFilter]) that it replaces.

    Parameters
    ----------
    parameterisation:
        The discrete parametric model.
    """

    def __init__(self, parameterisation: DiscreteParameterisation) -> None:
        self.parameterisation = parameterisation

    def init(self) -> PreviousSample:
        n = self.parameterisation.system.n_states
        return PreviousSample(x_prev=jnp.zeros(n), primed=jnp.asarray(False))

    def step(
        self, state: PreviousSample, x: jax.Array, u_prev: jax.Array, base: jax.Array | None = None
    ) -> tuple[PreviousSample, jax.Array, jax.Array, jax.Array]:
        """Take the measurement ``x`` at ``t_k``; ``u_prev`` was held over ``[t_{k-1}, t_k]``.

        Returns ``(state, z, phi, valid)`` as
        [`RegressionFilter.step`][asap.estimation._filters.RegressionFilter.step] does: the
        sample is valid when a previous measurement was held and every signal is finite; a
        non-finite ``x`` leaves the previous sample unprimed.
        """
        lp = self.parameterisation
        x = jnp.asarray(x, dtype=jnp.float64)
        u_prev = jnp.asarray(u_prev, dtype=jnp.float64)
        if x.shape != (lp.system.n_states,) or u_prev.shape != (lp.system.n_inputs,):
            raise ValueError(
                f"x must have shape ({lp.system.n_states},) and u_prev "
                f"({lp.system.n_inputs},), got {x.shape} and {u_prev.shape}"
            )
        phi, kappa = lp.signals(state.x_prev, u_prev, base)
        z = take(x, lp.rows) - kappa
        finite_x = all_finite(x)
        valid = state.primed & finite_x & all_finite(u_prev, phi, z)
        new = PreviousSample(
            x_prev=jnp.where(finite_x, x, state.x_prev), primed=finite_x
        )
        return new, jnp.where(valid, z, jnp.nan), jnp.where(valid, phi, jnp.nan), valid


class DiscreteEstimator(OnlineEstimator):
    """Estimate a discrete plant's unknown parameters from its sampled states and inputs.

    An [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] whose regression samples are
    the step function's own ([`OneStepRegression`][asap.estimation._discrete.OneStepRegression])
    instead of filtered ones: no pole, no hold, no bias from either. ``init``, ``update``,
    ``estimate``, the per-group views and the diagnostics (``eps``, ``excitation``,
    ``skipped``, ``rls.resets``) are the online estimator's, so that
    [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] takes it beside a controller whose continuous
    model has the same parameter vector as the plant's step.

    Parameters
    ----------
    parameterisation:
        The discrete parametric model
        ([`DiscreteParameterisation`][asap.estimation._discrete.DiscreteParameterisation]).
    rls:
        A [`DiscreteRLS`][asap.estimation._rls.DiscreteRLS] over all ``n_unknown`` parameters.
        ``p0`` is the prior variance of each parameter: scale it with the square of the
        parameter's size (a diagonal ``c * theta_nominal**2``), see Notes.
    ts:
        Sample period (s); default, and it must equal, the plant's.
    excitation_window:
        Time constant (s) of the excitation measure, as for
        [`OnlineEstimator`][asap.estimation._online.OnlineEstimator].

    Notes
    -----
    ``update(state, x_k, u_prev)`` at each sample with the measured state and the input
    held over the period that just ended; the first measurement only primes the
    regression. With the regressor ``phi`` and ``m = 1 + phi^T phi``, an estimate moves
    from its start once ``p0 * sum(phi^2 / m)`` over the samples reaches about 1. A
    parameter of size ``s`` has a regressor of size ``|z| / s``, so the ``p0`` that gives a
    unit parameter a given speed gives one of size ``s`` the same speed at ``s^2`` times
    that ``p0``.
    """

    def __init__(
        self,
        parameterisation: DiscreteParameterisation,
        rls: DiscreteRLS,
        ts: float | None = None,
        *,
        excitation_window: float = 10.0,
    ) -> None:
        if not isinstance(parameterisation, DiscreteParameterisation):
            raise TypeError(
                "parameterisation must be a DiscreteParameterisation, got "
                f"{type(parameterisation).__name__} (a LinearParameterisation of a System is "
                "estimated by OnlineEstimator)"
            )
        if not isinstance(rls, DiscreteRLS):
            raise TypeError(f"rls must be a DiscreteRLS, got {type(rls).__name__}")
        plant_ts = parameterisation.plant.ts
        ts = plant_ts if ts is None else as_positive("ts", ts)
        if not np.isclose(ts, plant_ts, rtol=1e-9, atol=0.0):
            raise ValueError(f"ts ({ts:g}) must equal the plant's ts ({plant_ts:g})")
        set_ = object.__setattr__
        set_(self, "parameterisation", parameterisation)
        set_(self, "rls", rls)
        set_(self, "ts", ts)
        set_(self, "pole", 1.0)
        set_(self, "hold", "zoh")
        set_(self, "excitation_window", excitation_window)
        super().__post_init__()
        # the one-step regression takes the place of the filters: init and update are
        # the online estimator's, fed with its samples
        set_(self, "_filter", OneStepRegression(parameterisation))

    @property
    def filter(self) -> OneStepRegression:
        """The one-step regression that stands where the filters are in
        [`OnlineEstimator`][asap.estimation._online.OnlineEstimator]."""
        return self._filter
