"""The gliding robotic fish ("Grace") in the sagittal plane, eqs. (18)-(29).

State ``(x, z, theta, v1, v3, w2)``: horizontal position (m), depth (m, positive
down), pitch (rad, positive nose-up), body-frame surge and heave velocities (m/s) and
pitch rate (rad/s). Inputs ``(rp1, m0)``: the movable-mass position along the body
x-axis (m) and the net buoyancy (kg, positive heavier than water).

The equations are the paper's (18)-(26) with the sign corrections of
``glider-parameters.md`` (checked there, and in the tests, by energy conservation with
the hydrodynamic forces off and by the stability of the steady glides)::

    xdot  = v1 cos(theta) + v3 sin(theta)                                          (18)
    zdot  = -v1 sin(theta) + v3 cos(theta)                                         (19)
    thdot = w2                                                                     (20)
    v1dot = (-(m3 + mbar) v3 w2 - m0 g sin(theta) + L sin(alpha) - D cos(alpha))
            / (m1 + mbar)                                                          (21)
    v3dot = (+(m1 + mbar) v1 w2 + m0 g cos(theta) - L cos(alpha) - D sin(alpha))
            / (m3 + mbar)                                                          (22)
    w2dot = (M2 + (m3 - m1) v1 v3 - mw g rw3 sin(theta) - mbar g rp1 cos(theta)) / J2  (23)

with ``L, D, M2`` of (24)-(26) and ``alpha = atan2(v3, v1)``. The printed (21) has
``+(m3 + mbar) v3 w2`` and the printed (22) ``-m0 g cos(theta) - L sin(alpha) -
D cos(alpha)``; with those signs the kinetic energy is not conserved and the glides
blow up.

Two forms are provided. [`glider_physical_dynamics`][asap.models.glider.glider_physical_dynamics] is
written in the physical parameters ([`GliderParameters`][asap.models.glider.GliderParameters]).
[`glider_dynamics`][asap.models.glider.glider_dynamics] is the same model in
the 18 lumped parameters of the linear parameterisation (27)-(29) (see
`LUMPED_NAMES` and [`LUMPED_FORMULAS`][asap.models.glider.LUMPED_FORMULAS]): it is linear in them
and affine in the inputs, so the regressor of each of (27)-(29) is exactly the Jacobian of ``f``
with respect to the parameters ([`glider_regressor`][asap.models.glider.glider_regressor] writes it
out).

At rest
-------
``V = sqrt(v1^2 + v3^2)`` and ``atan2(v3, v1)`` have singular derivatives at ``V = 0``,
and a controller differentiates ``f`` twice (eq. (9)). The model therefore uses

* ``V^2 sin(alpha) = V v3`` and ``V^2 cos(alpha) = V v1`` (no trigonometry of alpha),
  and ``V^2 = v1^2 + v3^2`` in ``M2``;
* ``V_eps = sqrt(v1^2 + v3^2 + eps^2)`` for the remaining factor ``V``;
* the half-angle form of atan2 with the same smoothing,
  ``alpha_eps = 2 atan(v3 / (v1 + V_eps))``, which equals ``atan2(v3, v1)`` when
  ``eps = 0`` and is smooth everywhere when ``eps > 0``.

With ``eps = SPEED_EPSILON = 1e-8 m/s`` the hydrodynamic terms differ from the exact
ones by a relative ``O((eps / (V cos(alpha / 2)))^2)``: below 1e-10 for ``V >= 1 mm/s``
and ``|alpha| <= 90 deg``, round-off at glide speeds. At rest (``v1 = v3 = 0``)
``alpha_eps = 0`` and the lift, drag and hydrodynamic moment vanish (they are
``O(V^2)``), leaving buoyancy, the restoring moments and the inertial coupling; ``f``
and its first and second derivatives are finite there (the Hessian of the hydrodynamic
terms is ``O(1)``, third derivatives ``O(1 / eps)``). One more place is special: exact
backward motion (``v1 < 0``, ``v3 = 0``), where ``atan2`` jumps from ``+pi`` to ``-pi``
and the exact model's lift and pitch moment are discontinuous. The smoothed model passes
through ``alpha = 0`` there within ``|v3| ~ eps^2 / |v1|``; the quadratic hydrodynamic
model is meaningless at such angles of attack anyway.

Parameter values
----------------
The paper takes its "true" parameters from its reference [22] without listing them.
The defaults are the one complete public set found, the Grace simulator of
COLAB2/GraceMIDCA (``midca/domains/grace/GraceAct.py``, function ``grace_dynam``), as
quoted in ``glider-parameters.md``. The body mass terms ``m2``, ``J1`` and ``J3``
(9.9 kg, 0.8 and 0.08 kg m^2 there) only enter out-of-plane motion and are omitted.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive, as_vector
from asap.system import System

SPEED_EPSILON = 1e-8
"""Speed (m/s) below which the hydrodynamic terms are smoothed, see the module notes."""

STATE_NAMES = ("x", "z", "theta", "v1", "v3", "w2")
INPUT_NAMES = ("rp1", "m0")

RP1_BOUND = 0.05
"""Movable-mass stroke either side of neutral (m) used by default.

The same bound as the CasADi/IPOPT NMPC anchor on this task (so that results compare
like with like) and inside the mechanical stroke (0.14 m, calibrated at half stroke,
i.e. +-0.07 m). The calibration data reach only +0.035 m on the positive side; useful
glides need |rp1| of 1 to 15 mm, so the bound rarely binds.
"""
M0_BOUND = 0.1
"""Net buoyancy bound (kg), from the GraceMIDCA simulator and calibration files."""


@dataclasses.dataclass(frozen=True)
class GliderParameters:
    """Physical parameters of the glider, eqs. (21)-(26).

    Defaults: COLAB2/GraceMIDCA ``grace_dynam`` (see ``glider-parameters.md``). Set
    ``rho = 0`` to switch the hydrodynamic forces off, ``rw3 = 0`` to remove the
    hull's restoring moment.
    """

    m1: float = 3.88  # kg, body-frame surge mass incl. added mass (grace_dynam; mbar not in it)
    m3: float = 5.32  # kg, body-frame heave mass incl. added mass (grace_dynam)
    mbar: float = 0.8  # kg, movable mass (grace_dynam)
    mw: float = 3.7  # kg, non-uniform hull mass as a point mass (grace_dynam)
    rw3: float = 0.0015  # m, offset of mw along body z (grace_dynam)
    J2: float = 0.05  # kg m^2, pitch inertia incl. added inertia (grace_dynam)
    rho: float = 1000.0  # kg/m^3, water (grace_dynam)
    S: float = 0.012  # m^2, reference area (grace_dynam)
    g: float = 9.8  # m/s^2 (grace_dynam)
    CD0: float = 0.45  # drag at alpha = 0 (grace_dynam)
    CDa: float = 17.59  # 1/rad^2, drag growth with alpha^2 (grace_dynam)
    CL0: float = 0.075  # lift at alpha = 0 (grace_dynam)
    CLa: float = 19.58  # 1/rad, lift slope (grace_dynam)
    CM0: float = 0.0076  # m, pitch moment at alpha = 0; no reference length (grace_dynam)
    CMa: float = 0.57  # m/rad, pitch moment slope, positive as in grace_dynam
    Kq2: float = -0.5  # m s/rad, pitch damping, negative (grace_dynam)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("m1", "m3", "J2", "g"):
                as_positive(f.name, value)
            elif f.name in ("mbar", "mw", "rho", "S"):
                as_positive(f.name, value, allow_zero=True)
            else:
                as_vector(f.name, value, 1)
            object.__setattr__(self, f.name, float(value))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Field names, in the order of `as_array`."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def as_array(self) -> np.ndarray:
        """The parameters as a float64 vector in the order of `names`."""
        return np.array(dataclasses.astuple(self), dtype=np.float64)


LUMPED_FORMULAS: dict[str, str] = {
    # (27), the v1 equation, divided by m1 + mbar
    "theta11": "(m3 + mbar) / (m1 + mbar)",
    "theta12": "g / (m1 + mbar)",
    "theta13": "rho S CL0 / (2 (m1 + mbar))",
    "theta14": "rho S CLa / (2 (m1 + mbar))",
    "theta15": "rho S CD0 / (2 (m1 + mbar))",
    "theta16": "rho S CDa / (2 (m1 + mbar))",
    # (28), the v3 equation, divided by m3 + mbar
    "theta21": "(m1 + mbar) / (m3 + mbar)",
    "theta22": "g / (m3 + mbar)",
    "theta23": "rho S CL0 / (2 (m3 + mbar))",
    "theta24": "rho S CLa / (2 (m3 + mbar))",
    "theta25": "rho S CD0 / (2 (m3 + mbar))",
    "theta26": "rho S CDa / (2 (m3 + mbar))",
    # (29), the w2 equation, divided by J2
    "theta31": "(m3 - m1) / J2",
    "theta32": "mw g rw3 / J2",
    "theta33": "mbar g / J2",
    "theta34": "rho S CM0 / (2 J2)",
    "theta35": "rho S CMa / (2 J2)",
    "theta36": "-rho S Kq2 / (2 J2)",
}
"""The lumped parameters of (27)-(29) as functions of
[`GliderParameters`][asap.models.glider.GliderParameters]."""

LUMPED_NAMES: tuple[str, ...] = tuple(LUMPED_FORMULAS)

REGRESSOR_FORMULAS: dict[str, str] = {
    "theta11": "-v3 w2",
    "theta12": "-m0 sin(theta)",
    "theta13": "V v3",
    "theta14": "alpha V v3",
    "theta15": "-V v1",
    "theta16": "-alpha^2 V v1",
    "theta21": "v1 w2",
    "theta22": "m0 cos(theta)",
    "theta23": "-V v1",
    "theta24": "-alpha V v1",
    "theta25": "-V v3",
    "theta26": "-alpha^2 V v3",
    "theta31": "v1 v3",
    "theta32": "-sin(theta)",
    "theta33": "-rp1 cos(theta)",
    "theta34": "V^2",
    "theta35": "alpha V^2",
    "theta36": "-V^2 w2",
}
"""The regressor entry that multiplies each lumped parameter (``V v3 = V^2 sin(alpha)``)."""


def lumped_parameters(phys: GliderParameters | None = None) -> np.ndarray:
    """The 18 lumped parameters ``theta*`` of (27)-(29), in the order of `LUMPED_NAMES`.

    Each is a ratio of physical parameters
    ([`LUMPED_FORMULAS`][asap.models.glider.LUMPED_FORMULAS]), positive for
    the default glider: the sign of each term sits in the regressor, which follows the
    corrected (21)-(23). (27) as printed pairs ``theta11`` with ``-v3 w2`` although
    the printed (21) has ``+(m3 + mbar) v3 w2``; the corrected (21) agrees with (27).
    ``theta36`` carries the minus sign of the (negative) damping ``Kq2``.

    Parameters
    ----------
    phys:
        Physical parameters; the defaults when ``None``.

    Returns
    -------
    numpy.ndarray
        ``(18,)`` float64: rows of six for the v1, v3 and w2 equations.
    """
    p = GliderParameters() if phys is None else phys
    if not isinstance(p, GliderParameters):
        raise TypeError(f"phys must be a GliderParameters, got {type(p).__name__}")
    m1b, m3b = p.m1 + p.mbar, p.m3 + p.mbar
    q = 0.5 * p.rho * p.S
    return np.array(
        [
            m3b / m1b,
            p.g / m1b,
            q * p.CL0 / m1b,
            q * p.CLa / m1b,
            q * p.CD0 / m1b,
            q * p.CDa / m1b,
            m1b / m3b,
            p.g / m3b,
            q * p.CL0 / m3b,
            q * p.CLa / m3b,
            q * p.CD0 / m3b,
            q * p.CDa / m3b,
            (p.m3 - p.m1) / p.J2,
            p.mw * p.g * p.rw3 / p.J2,
            p.mbar * p.g / p.J2,
            q * p.CM0 / p.J2,
            q * p.CMa / p.J2,
            -q * p.Kq2 / p.J2,
        ],
        dtype=np.float64,
    )


# ---------------------------------------------------------------------- the model
def smoothed_speed_and_alpha(
    v1: jax.Array, v3: jax.Array, speed_epsilon: float = SPEED_EPSILON
) -> tuple[jax.Array, jax.Array]:
    """``(V_eps, alpha_eps)``: speed and angle of attack, smooth at rest.

    ``V_eps = sqrt(v1^2 + v3^2 + eps^2)`` and ``alpha_eps = 2 atan(v3 / (v1 + V_eps))``
    (the half-angle form of ``atan2(v3, v1)``). The denominator ``v1 + V_eps`` is
    positive whenever ``eps > 0``; for ``v1 < 0`` it is computed as
    ``(v3^2 + eps^2) / (V_eps - v1)``, the same number without cancellation.
    """
    eps_sq = speed_epsilon**2
    speed = jnp.sqrt(v1**2 + v3**2 + eps_sq)
    # Both branches are finite everywhere (|v1| keeps the unused one away from 0/0),
    # so that the derivatives through jnp.where stay finite.
    denominator = jnp.where(v1 >= 0.0, v1 + speed, (v3**2 + eps_sq) / (speed + jnp.abs(v1)))
    return speed, 2.0 * jnp.arctan(v3 / denominator)


def _kinematics(x: jax.Array) -> jax.Array:
    """(18)-(20)."""
    pitch, v1, v3, w2 = x[2], x[3], x[4], x[5]
    c, s = jnp.cos(pitch), jnp.sin(pitch)
    return jnp.stack([v1 * c + v3 * s, -v1 * s + v3 * c, w2])


def glider_regressor(x: jax.Array, u: jax.Array, speed_epsilon: float = SPEED_EPSILON) -> jax.Array:
    """The regressors ``phi`` of (27)-(29), one row per equation, ``(3, 6)``.

    Row ``i`` times the lumped parameters ``theta_i1 .. theta_i6`` is the
    acceleration of (21), (22) or (23) (see
    [`REGRESSOR_FORMULAS`][asap.models.glider.REGRESSOR_FORMULAS]). The paper
    applies the filter ``1 / (s + 1)`` to these to form (27)-(29); that filtering
    belongs to the estimator.
    """
    pitch, v1, v3, w2 = x[2], x[3], x[4], x[5]
    rp1, m0 = u[0], u[1]
    speed, alpha = smoothed_speed_and_alpha(v1, v3, speed_epsilon)
    c, s = jnp.cos(pitch), jnp.sin(pitch)
    vv1 = speed * v1  # V^2 cos(alpha)
    vv3 = speed * v3  # V^2 sin(alpha)
    v_sq = v1**2 + v3**2  # V^2, smooth as it stands
    return jnp.stack(
        [
            jnp.stack([-v3 * w2, -m0 * s, vv3, alpha * vv3, -vv1, -(alpha**2) * vv1]),
            jnp.stack([v1 * w2, m0 * c, -vv1, -alpha * vv1, -vv3, -(alpha**2) * vv3]),
            jnp.stack([v1 * v3, -s, -rp1 * c, v_sq, alpha * v_sq, -v_sq * w2]),
        ]
    )


def glider_dynamics(
    x: jax.Array, u: jax.Array, theta: jax.Array, speed_epsilon: float = SPEED_EPSILON
) -> jax.Array:
    """The glider in the lumped parameters, (18)-(20) and (27)-(29): ``xdot``.

    Linear in ``theta`` (the 18 values of
    [`lumped_parameters`][asap.models.glider.lumped_parameters]) and affine in
    ``u = (rp1, m0)``.

    Parameters
    ----------
    x:
        ``(6,)`` state ``(x, z, theta, v1, v3, w2)``.
    u:
        ``(2,)`` input ``(rp1, m0)`` in m and kg.
    theta:
        ``(18,)`` lumped parameters, in the order of `LUMPED_NAMES`.
    speed_epsilon:
        The smoothing speed at rest (m/s), see the module notes.
    """
    phi = glider_regressor(x, u, speed_epsilon)
    accelerations = jnp.sum(phi * jnp.reshape(jnp.asarray(theta), (3, 6)), axis=1)
    return jnp.concatenate([_kinematics(x), accelerations])


def glider_physical_dynamics(
    x: jax.Array,
    u: jax.Array,
    phys: GliderParameters | jax.Array,
    speed_epsilon: float = SPEED_EPSILON,
) -> jax.Array:
    """The glider in its physical parameters, the corrected (18)-(26): ``xdot``.

    Parameters
    ----------
    x:
        ``(6,)`` state ``(x, z, theta, v1, v3, w2)``.
    u:
        ``(2,)`` input ``(rp1, m0)`` in m and kg.
    phys:
        A [`GliderParameters`][asap.models.glider.GliderParameters], or its values as a vector in
        the order of [`GliderParameters.names`][asap.models.glider.GliderParameters.names] (so that
        a [`System`][asap.system.System] can carry them).
    speed_epsilon:
        The smoothing speed at rest (m/s), see the module notes.
    """
    if isinstance(phys, GliderParameters):
        phys = phys.as_array()
    m1, m3, mbar, mw, rw3, J2, rho, S, g, CD0, CDa, CL0, CLa, CM0, CMa, Kq2 = (
        jnp.asarray(phys)[i] for i in range(16)
    )
    pitch, v1, v3, w2 = x[2], x[3], x[4], x[5]
    rp1, m0 = u[0], u[1]
    speed, alpha = smoothed_speed_and_alpha(v1, v3, speed_epsilon)
    c, s = jnp.cos(pitch), jnp.sin(pitch)
    q = 0.5 * rho * S
    lift_per_v_sq = q * (CL0 + CLa * alpha)  # L / V^2, (24)
    drag_per_v_sq = q * (CD0 + CDa * alpha**2)  # D / V^2, (25)
    # L sin(alpha) - D cos(alpha) and -L cos(alpha) - D sin(alpha), with
    # V^2 sin(alpha) = V v3 and V^2 cos(alpha) = V v1 (smooth at rest).
    force1 = speed * (lift_per_v_sq * v3 - drag_per_v_sq * v1)
    force3 = -speed * (lift_per_v_sq * v1 + drag_per_v_sq * v3)
    moment = q * (v1**2 + v3**2) * (CM0 + CMa * alpha + Kq2 * w2)  # M2, (26)
    m1b, m3b = m1 + mbar, m3 + mbar
    v1dot = (-m3b * v3 * w2 - m0 * g * s + force1) / m1b
    v3dot = (m1b * v1 * w2 + m0 * g * c + force3) / m3b
    w2dot = (moment + (m3 - m1) * v1 * v3 - mw * g * rw3 * s - mbar * g * rp1 * c) / J2
    return jnp.concatenate([_kinematics(x), jnp.stack([v1dot, v3dot, w2dot])])


# ---------------------------------------------------------------------- systems
def _moving_states(count: int = 8, seed: int = 0) -> np.ndarray:
    """States of a moving glider (V in [0.1, 0.5] m/s, |alpha| <= 0.35 rad).

    The model is defined at rest too, but a check of the model belongs where it is
    used: gliding, not at the singular point of its smoothing.
    """
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.1, 0.5, count)
    alpha = rng.uniform(-0.35, 0.35, count)
    return np.column_stack(
        [
            rng.uniform(0.0, 10.0, count),
            rng.uniform(0.0, 3.0, count),
            rng.uniform(-0.8, 0.8, count),
            speed * np.cos(alpha),
            speed * np.sin(alpha),
            rng.uniform(-0.2, 0.2, count),
        ]
    )


_STATE_SCALE = (1.0, 1.0, 0.5, 0.3, 0.05, 0.1)  # m, m, rad, m/s, m/s, rad/s while gliding
_DEFAULT_BOUNDS = ((-RP1_BOUND, -M0_BOUND), (RP1_BOUND, M0_BOUND))


def _with_epsilon(dynamics, speed_epsilon: float):
    speed_epsilon = as_positive("speed_epsilon", speed_epsilon)
    if speed_epsilon == SPEED_EPSILON:
        return dynamics
    return functools.partial(dynamics, speed_epsilon=speed_epsilon)


def glider(
    params: GliderParameters | Sequence[float] | Mapping[str, float] | np.ndarray | None = None,
    *,
    input_bounds=_DEFAULT_BOUNDS,
    speed_epsilon: float = SPEED_EPSILON,
) -> System:
    """The glider as a [`System`][asap.system.System] in the lumped parameters (27)-(29).

    Parameters
    ----------
    params:
        The lumped parameters: ``None`` for those of the default
        [`GliderParameters`][asap.models.glider.GliderParameters], a
        [`GliderParameters`][asap.models.glider.GliderParameters], or 18 values (a
        sequence in the order of `LUMPED_NAMES`, or a mapping with those keys).
    input_bounds:
        ``(lower, upper)`` on ``(rp1, m0)``; by default ``|rp1| <= RP1_BOUND = 0.05 m``
        and ``|m0| <= M0_BOUND = 0.1 kg``.
    speed_epsilon:
        The smoothing speed at rest (m/s), see the module notes.

    Returns
    -------
    System
        ``glider_dynamics`` with ``param_names = LUMPED_NAMES``.
    """
    if params is None:
        params = lumped_parameters()
    elif isinstance(params, GliderParameters):
        params = lumped_parameters(params)
    elif isinstance(params, Mapping):
        if set(params) != set(LUMPED_NAMES):
            raise ValueError(f"params must have the keys {LUMPED_NAMES}, got {tuple(params)}")
        params = [params[name] for name in LUMPED_NAMES]
    params = as_vector("params", params, len(LUMPED_NAMES))
    return System(
        _with_epsilon(glider_dynamics, speed_epsilon),
        n_states=6,
        n_inputs=2,
        params=params,
        state_names=STATE_NAMES,
        input_names=INPUT_NAMES,
        param_names=LUMPED_NAMES,
        input_bounds=input_bounds,
        name="glider",
        sample_states=_moving_states(),
        state_scale=_STATE_SCALE,
    )


def glider_physical(
    phys: GliderParameters | None = None,
    *,
    input_bounds=_DEFAULT_BOUNDS,
    speed_epsilon: float = SPEED_EPSILON,
) -> System:
    """The glider as a [`System`][asap.system.System] in its physical parameters.

    The parameter vector holds the fields of ``phys`` (default
    [`GliderParameters`][asap.models.glider.GliderParameters]), named by
    [`GliderParameters.names`][asap.models.glider.GliderParameters.names]; the model is
    not linear in them. Bounds and smoothing as in [`glider`][asap.models.glider.glider].
    """
    phys = GliderParameters() if phys is None else phys
    if not isinstance(phys, GliderParameters):
        raise TypeError(f"phys must be a GliderParameters, got {type(phys).__name__}")
    return System(
        _with_epsilon(glider_physical_dynamics, speed_epsilon),
        n_states=6,
        n_inputs=2,
        params=phys.as_array(),
        state_names=STATE_NAMES,
        input_names=INPUT_NAMES,
        param_names=GliderParameters.names(),
        input_bounds=input_bounds,
        name="glider_physical",
        sample_states=_moving_states(),
        state_scale=_STATE_SCALE,
    )
