"""The tail-actuated robotic fish: the averaged planar model (30)-(35) of the paper.

State ``x = (x, y, psi, v1, v2, omega)``: position in the world frame (m), yaw (rad),
surge and sway velocity in the body frame (m/s) and yaw rate (rad/s), eqs. (30)-(35)::

    xdot     = v1 cos(psi) - v2 sin(psi)                                     (30)
    ydot     = v1 sin(psi) + v2 cos(psi)                                     (31)
    psidot   = omega                                                         (32)
    v1dot    = t11 v2 omega - t12 v1 V + t13 v2 V beta + t14 omega_a^2 w1    (33)
    v2dot    = -t21 v1 omega - t22 v2 V - t23 v1 V beta + t24 omega_a^2 w2   (34)
    omegadot = t31 v1 v2 - t32 omega |omega| - t33 omega_a^2 w2              (35)

with ``V = sqrt(v1^2 + v2^2)`` and the sideslip angle ``beta = atan2(v2, v1)`` (the
paper's ``arctan(v2 / v1)``, equal to it for forward swimming). In (35) ``J3`` divides the
whole right-hand side, as in the source model (Wang & Tan 2015); the paper's print puts
it on the last term only. ``omega^2 sgn(omega)`` is written ``omega |omega|``.

**Lumped parameters** (36)-(38): the eleven ``t_ij`` above, each a named function of the
physical parameters (see [`lumped_from_physical`][asap.models.robotic_fish.lumped_from_physical])::

    t11 = m2 / m1        t12 = c1 / m1        t13 = c2 / m1     t14 = Kf m L^2 / (12 m1)
    t21 = m1 / m2        t22 = c1 / m2        t23 = c2 / m2     t24 = Kf m L^2 / (4 m2)
    t31 = (m1 - m2) / J3 t32 = c4 / J3        t33 = Km m L^2 c / (4 J3)

The flapping frequency ``omega_a`` is kept out of the lumps: it is an argument of
[`robotic_fish`][asap.models.robotic_fish.robotic_fish] (the paper's study uses ``3 pi / 2``; the
real runs were recorded at 1 Hz, ``2 pi``), so lumps identified at one frequency carry over to
another as the averaged model predicts (input gains scale with ``omega_a^2``). The model is linear
in the eleven lumps, so its linear parameterisation (36)-(38) is exact.

**Inputs.** (33)-(35) are not affine in the controlled ``(alpha_a^2, alpha_0)``. The
model is written in the *virtual inputs*::

    w1 = alpha_a^2 (3 - 3/2 alpha_0^2 - 3/8 alpha_a^2),   w2 = alpha_a^2 alpha_0

in which it is affine (and still linear in the parameters).
[`virtual_inputs`][asap.models.robotic_fish.virtual_inputs] maps
amplitude and bias to ``w``; [`physical_inputs`][asap.models.robotic_fish.physical_inputs] maps a
``w`` back to an amplitude in ``[0, 30 deg]`` and a bias in ``[-47 deg, 47 deg]``, first moving
``w`` to the closest reachable point
([`project_virtual_inputs`][asap.models.robotic_fish.project_virtual_inputs]).
[`virtual_input_bounds`][asap.models.robotic_fish.virtual_input_bounds] is the
box the controller saturates ``w`` to.

**Default parameters** `FISH_LUMPED_PARAMS`: identified from the real swimming
runs of the MSU robotic fish, see `FISH_PARAMS_PROVENANCE`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive, as_vector
from asap.system import System

#: Flapping frequency of the paper's tracking study (rad/s).
OMEGA_A_STUDY = 3.0 * np.pi / 2.0
#: Flapping frequency at which the real runs were recorded, 1 Hz (rad/s).
OMEGA_A_DATA = 2.0 * np.pi
#: Physical limits of the tail: flapping amplitude ``0..30 deg``, bias ``-47..47 deg``.
MAX_AMPLITUDE = float(np.deg2rad(30.0))
MAX_BIAS = float(np.deg2rad(47.0))

STATE_NAMES = ("x", "y", "psi", "v1", "v2", "omega")
INPUT_NAMES = ("w1", "w2")
LUMPED_NAMES = (
    "theta11", "theta12", "theta13", "theta14",
    "theta21", "theta22", "theta23", "theta24",
    "theta31", "theta32", "theta33",
)  # fmt: skip
PHYSICAL_NAMES = ("m1", "m2", "J3", "c1", "c2", "c4", "Kf", "Km", "m", "L", "c")
#: What each lump stands for (units with ``omega_a`` factored out).
LUMPED_MEANING = {
    "theta11": "m2 / m1 (surge: sway-yaw coupling)",
    "theta12": "c1 / m1 [1/m] (surge drag)",
    "theta13": "c2 / m1 [1/m] (surge: sideslip lift)",
    "theta14": "Kf m L^2 / (12 m1) [m] (surge thrust gain per omega_a^2)",
    "theta21": "m1 / m2 (sway: surge-yaw coupling)",
    "theta22": "c1 / m2 [1/m] (sway drag)",
    "theta23": "c2 / m2 [1/m] (sway: sideslip lift)",
    "theta24": "Kf m L^2 / (4 m2) [m] (sway force gain per omega_a^2)",
    "theta31": "(m1 - m2) / J3 [1/m^2] (Munk moment)",
    "theta32": "c4 / J3 (quadratic yaw damping)",
    "theta33": "Km m L^2 c / (4 J3) (yaw moment gain per omega_a^2)",
}

# ---------------------------------------------------------------------------- defaults
#: Lumped parameters (36)-(38) identified from the real runs (``omega_a`` factored out;
#: recorded at ``omega_a = 2 pi``); see `FISH_PARAMS_PROVENANCE`.
FISH_LUMPED_PARAMS: dict[str, float] = {
    "theta11": 1.9989552938142128,
    "theta12": 0.5229711265345229,
    "theta13": 19.871355672535667,
    "theta14": 0.0013148218065716626,
    "theta21": 0.5002613130441236,
    "theta22": 0.261622222444325,
    "theta23": 9.940870480709487,
    "theta24": 0.00197326345012376,
    "theta31": -167.78847180959812,
    "theta32": 10.04835388041303,
    "theta33": 0.10865843363272322,
}
#: The same fit as physical combinations, ``m1`` the unit of mass and ``J3`` of inertia
#: (see [`lumped_from_reduced`][asap.models.robotic_fish.lumped_from_reduced]).
FISH_REDUCED_PARAMS: dict[str, float] = {
    "m2/m1": 1.9989552938142128,
    "c1/m1": 0.5229711265345229,
    "c2/m1": 19.871355672535667,
    "KfmL2/m1": 0.01577786167885995,
    "m1/J3": 167.96394478170077,
    "c4/J3": 10.04835388041303,
    "KmmL2c/J3": 0.4346337345308929,
}
FISH_PARAMS_PROVENANCE = """\
Identified 2026-12-13 from the 54 open-loop runs (27 folders Amp{15,20,30}Bias{-50..50},
1 Hz flapping) of the MSU tail-actuated robotic fish, repository
giorgosmamakoukas/dataDrivenControlOfRoboticFish, folder trainingData, commit c839619
(copied to shared/data/robotic-fish), with

    asap.identification.identify_fish("shared/data/robotic-fish", out_dir=OUT)
    (CLI: asap identify fish --data shared/data/robotic-fish --out OUT)

structure "paper": (33)-(35), all lumps from one physical set (lumped_from_reduced);
filtered-regressor batch LS start, output-error Levenberg-Marquardt (RK4 at the 30 Hz
sample step, initial states = the measurement low-passed at 0.7 Hz at t0); 71 s on the
shared 2-core CPU machine (load about 4) for three structures with 27 folds each.
NRMSE of v1, v2, omega, pooled over all samples (low-passed: against the measurement
low-passed at 0.7 Hz, over its std):
    fit                 raw 0.404 0.754 0.927   low-passed 0.213 0.362 0.290
    leave-one-folder-out
      held-out          raw 0.409 0.760 0.928   low-passed 0.225 0.384 0.306
    constant per run    raw 0.604 0.744 0.929   low-passed 0.523 0.310 0.267 (an oracle)
The tail-beat wobble alone bounds the raw figures from below at about 0.36, 0.71, 0.92.
Across the 27 folds the free values move by -5..+7 % (c1/m1 and the yaw ones by -20..+26 %).
On runs simulated with the real runs' noise the surge and sway lumps come back within
about 20 % and steady turns within 25 %, but the yaw lumps' common scale (1/J3, the yaw
time constant) is not identified: read theta31..theta33 as a plausible set, not a
measurement. Physically: m2 = 2.0 m1 (sway added mass), J3 / m1 = 0.006 m^2 (radius
of gyration 7.7 cm). The Munk moment theta31 < 0 with no linear yaw damping makes
straight swimming a weak saddle (the quadratic damping bounds the drift): a property of
the data under (35), also found by the first fit of the data's README."""


# ---------------------------------------------------------------------------- physics
def lumped_from_physical(physical: Mapping[str, float]) -> dict[str, float]:
    """The lumped parameters (36)-(38) of a physical parameter set.

    Parameters
    ----------
    physical:
        A mapping with the keys of `PHYSICAL_NAMES`: masses including added mass
        ``m1`` (surge) and ``m2`` (sway), yaw inertia ``J3``, drag coefficients ``c1``,
        ``c2`` (lift-like sideslip term) and ``c4`` (yaw), the tail's force and moment
        coefficients ``Kf``, ``Km``, the mass per unit length ``m`` of water displaced by
        the tail, the tail length ``L`` and the moment arm ``c``.

    Returns
    -------
    dict
        ``theta11 .. theta33`` as in the module docstring, with ``omega_a`` factored out.
    """
    missing = [k for k in PHYSICAL_NAMES if k not in physical]
    if missing:
        raise KeyError(f"physical parameters missing: {missing}")
    p = {k: float(physical[k]) for k in PHYSICAL_NAMES}
    for k in ("m1", "m2", "J3"):
        as_positive(k, p[k])
    thrust = p["Kf"] * p["m"] * p["L"] ** 2
    moment = p["Km"] * p["m"] * p["L"] ** 2 * p["c"]
    return {
        "theta11": p["m2"] / p["m1"],
        "theta12": p["c1"] / p["m1"],
        "theta13": p["c2"] / p["m1"],
        "theta14": thrust / (12.0 * p["m1"]),
        "theta21": p["m1"] / p["m2"],
        "theta22": p["c1"] / p["m2"],
        "theta23": p["c2"] / p["m2"],
        "theta24": thrust / (4.0 * p["m2"]),
        "theta31": (p["m1"] - p["m2"]) / p["J3"],
        "theta32": p["c4"] / p["J3"],
        "theta33": moment / (4.0 * p["J3"]),
    }


def lumped_from_reduced(q: jax.Array) -> jax.Array:
    """The eleven lumps of the seven identifiable physical combinations ``q``.

    Kinematic data fix the physical parameters only up to a common mass scale. With
    ``m1`` as the unit of mass and ``J3`` as the unit of inertia they are ``q = (m2/m1,
    c1/m1, c2/m1, Kf m L^2/m1, m1/J3, c4/J3, Km m L^2 c/J3)``. The sway lumps (34) then
    follow from the surge ones (33) and the Munk moment ``t31 = (1 - m2/m1) m1/J3`` from
    the mass ratio and ``J3 > 0``: this is the constrained set the identification fits,
    so that near-collinear sway regressors cannot cancel. The yaw damping and moment
    gain are per ``J3`` (they are ``t32`` and ``4 t33``), which keeps them from trading
    off against ``m1/J3`` in a fit.
    """
    r21, c1, c2, thrust, inv_j3, c4, moment = (q[i] for i in range(7))
    return jnp.stack(
        [
            r21,
            c1,
            c2,
            thrust / 12.0,
            1.0 / r21,
            c1 / r21,
            c2 / r21,
            thrust / (4.0 * r21),
            (1.0 - r21) * inv_j3,
            c4,
            moment / 4.0,
        ]
    )


REDUCED_NAMES = ("m2/m1", "c1/m1", "c2/m1", "KfmL2/m1", "m1/J3", "c4/J3", "KmmL2c/J3")


def reduced_from_lumped(theta: jax.Array) -> np.ndarray:
    """Inverse of [`lumped_from_reduced`][asap.models.robotic_fish.lumped_from_reduced] on its image
    (reads the 7 free lumps)."""
    t = np.asarray(theta, dtype=np.float64)
    r21 = t[0]
    inv_j3 = t[8] / (1.0 - r21) if abs(1.0 - r21) > 1e-12 else np.nan
    return np.array([r21, t[1], t[2], 12.0 * t[3], inv_j3, t[9], 4.0 * t[10]])


# ---------------------------------------------------------------------------- dynamics
def _speed_and_sideslip(v1: jax.Array, v2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``V = |(v1, v2)|`` and ``beta = atan2(v2, v1)``, with finite derivatives at rest.

    At ``v1 = 0``, ``v2 != 0`` both are smooth (``atan2`` has no singularity there, unlike
    ``arctan(v2 / v1)``). At rest their derivatives do not exist; the sideslip terms
    ``V beta v_i`` are ``O(|v|^2)`` there (C1, zero gradient), so ``V`` and ``beta`` are
    frozen at 0 through the double-``where`` trick: values, gradients and Hessians of the
    vector field stay finite (the Hessian of those terms at rest is reported as 0; the
    true one is direction-dependent). The branch cut of ``atan2`` lies on ``v1 < 0,
    v2 = 0`` (swimming backwards), outside the model's domain of validity.
    """
    sq = v1 * v1 + v2 * v2
    rest = sq == 0.0
    speed = jnp.where(rest, 0.0, jnp.sqrt(jnp.where(rest, 1.0, sq)))
    beta = jnp.where(rest, 0.0, jnp.arctan2(jnp.where(rest, 0.0, v2), jnp.where(rest, 1.0, v1)))
    return speed, beta


def fish_velocity_field(v: jax.Array, w: jax.Array, theta: jax.Array, omega_a: float) -> jax.Array:
    """``(v1, v2, omega)dot`` of (33)-(35): the velocity subsystem, free of the pose.

    Parameters
    ----------
    v:
        ``(v1, v2, omega)``.
    w:
        Virtual inputs ``(w1, w2)``, see
        [`virtual_inputs`][asap.models.robotic_fish.virtual_inputs].
    theta:
        The eleven lumps ``theta11 .. theta33`` in the order of `LUMPED_NAMES`.
    omega_a:
        Flapping frequency (rad/s).
    """
    v1, v2, omega = v[0], v[1], v[2]
    t11, t12, t13, t14, t21, t22, t23, t24, t31, t32, t33 = (theta[i] for i in range(11))
    speed, beta = _speed_and_sideslip(v1, v2)
    wa2 = omega_a * omega_a
    return jnp.stack(
        [
            t11 * v2 * omega - t12 * v1 * speed + t13 * v2 * speed * beta + t14 * wa2 * w[0],
            -t21 * v1 * omega - t22 * v2 * speed - t23 * v1 * speed * beta + t24 * wa2 * w[1],
            # omega |omega| is omega^2 sgn(omega) of (35), C1 with finite derivatives at 0
            t31 * v1 * v2 - t32 * omega * jnp.abs(omega) - t33 * wa2 * w[1],
        ]
    )


def fish_dynamics(x: jax.Array, w: jax.Array, theta: jax.Array, omega_a: float) -> jax.Array:
    """The vector field (30)-(35) in the lumped parameters and virtual inputs.

    Parameters
    ----------
    x:
        ``(x, y, psi, v1, v2, omega)``.
    w:
        Virtual inputs ``(w1, w2)``, see
        [`virtual_inputs`][asap.models.robotic_fish.virtual_inputs].
    theta:
        The eleven lumps ``theta11 .. theta33`` in the order of `LUMPED_NAMES`.
    omega_a:
        Flapping frequency (rad/s).
    """
    psi, v1, v2, omega = x[2], x[3], x[4], x[5]
    cos, sin = jnp.cos(psi), jnp.sin(psi)
    pose_dot = jnp.stack([v1 * cos - v2 * sin, v1 * sin + v2 * cos, omega])
    return jnp.concatenate([pose_dot, fish_velocity_field(x[3:6], w, theta, omega_a)])


# ---------------------------------------------------------------------------- inputs
def virtual_inputs(alpha_a: jax.Array, alpha_0: jax.Array) -> jax.Array:
    """Virtual inputs ``w = (w1, w2)`` of a flapping amplitude and bias (rad).

    ``w1 = alpha_a^2 (3 - 3/2 alpha_0^2 - 3/8 alpha_a^2)`` is the thrust factor of (33),
    ``w2 = alpha_a^2 alpha_0`` the side force and moment factor of (34)-(35). Broadcasts;
    returns ``(..., 2)``.
    """
    a = jnp.asarray(alpha_a) ** 2
    b = jnp.asarray(alpha_0)
    a, b = jnp.broadcast_arrays(a, b)
    return jnp.stack([a * (3.0 - 1.5 * b * b - 0.375 * a), a * b], axis=-1)


def virtual_input_bounds(
    max_amplitude: float = MAX_AMPLITUDE, max_bias: float = MAX_BIAS
) -> tuple[np.ndarray, np.ndarray]:
    """The box ``[0, w1_max] x [-w2_max, w2_max]`` that contains the reachable ``w``.

    ``w1_max = A^2 (3 - 3/8 A^2)`` (full amplitude, no bias), ``w2_max = A^2 B`` (full
    amplitude and bias), with ``A = max_amplitude``, ``B = max_bias`` (rad). It is the
    tightest box; its corners are not reachable (full thrust needs zero bias), so a
    saturated ``w`` still goes through
    [`project_virtual_inputs`][asap.models.robotic_fish.project_virtual_inputs].
    """
    a = as_positive("max_amplitude", max_amplitude) ** 2
    b = as_positive("max_bias", max_bias)
    if 1.5 * b * b + 0.375 * a >= 3.0:
        raise ValueError("max_amplitude and max_bias too large: w1 must stay increasing in a")
    return np.array([0.0, -a * b]), np.array([a * (3.0 - 0.375 * a), a * b])


def _amplitude_sq(w1: jax.Array, w2: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Solve ``a (3 - 3/8 a) - 3/2 w2^2 / a = w1`` for ``a = alpha_a^2`` in ``[lo, hi]``.

    The left side is increasing in ``a`` on that interval, so bisection always converges;
    64 halvings of an interval narrower than 1 reach round-off.
    """

    def g(a):
        safe = jnp.where(a > 0.0, a, 1.0)
        return a * (3.0 - 0.375 * a) - jnp.where(a > 0.0, 1.5 * w2 * w2 / safe, 0.0) - w1

    def body(_, bracket):
        a_lo, a_hi = bracket
        mid = 0.5 * (a_lo + a_hi)
        up = g(mid) < 0.0
        return jnp.where(up, mid, a_lo), jnp.where(up, a_hi, mid)

    a_lo, a_hi = jax.lax.fori_loop(0, 64, body, (lo, hi))
    # on the full-bias edge the root is lo itself; return it exactly (sqrt(a) would
    # turn a round-off residue near a = 0 into a visible amplitude)
    return jnp.where(g(lo) >= 0.0, lo, 0.5 * (a_lo + a_hi))


PRIORITIES = ("w2", "w1")


def project_virtual_inputs(
    w: jax.Array,
    max_amplitude: float = MAX_AMPLITUDE,
    max_bias: float = MAX_BIAS,
    priority: str = "w2",
) -> jax.Array:
    """The reachable virtual input closest to ``w``, keeping ``w2`` (or ``w1``) first.

    The reachable set is the image of ``[0, A] x [-B, B]`` under
    [`virtual_inputs`][asap.models.robotic_fish.virtual_inputs].
    For each ``|w2| <= A^2 B`` its section at fixed ``w2`` is an interval of ``w1``
    (``w1`` increases with amplitude at fixed ``w2``), from the full-bias edge
    ``w1_lo = (|w2| / B) (3 - 3/2 B^2 - 3/8 |w2| / B)`` to the full-amplitude edge
    ``w1_hi = A^2 (3 - 3/8 A^2) - 3/2 w2^2 / A^2``.

    ``priority="w2"`` (default): clip ``w2`` to ``[-A^2 B, A^2 B]``, then ``w1`` to
    ``[w1_lo(w2), w1_hi(w2)]``: the closest reachable point that keeps the turning
    input (lexicographic: ``|dw2|`` first, then ``|dw1|``). A turn asked for without
    thrust gets the thrust it needs.

    ``priority="w1"``: clip ``w1`` to ``[0, w1_max]``, then ``w2`` to the interval
    ``[-w2_max(w1), w2_max(w1)]`` reachable at that ``w1`` (``|dw1|`` first): the
    thrust asked for, and as much turning as it allows. A turn asked for without thrust
    is dropped. ``w2_max(w1)`` is on the full-bias edge, ``B s`` with ``s = alpha_a^2``
    the smaller root of ``s (3 - 3/2 B^2) - 3/8 s^2 = w1``, up to the corner
    ``(A, B)``, and on the full-amplitude edge, ``A sqrt((w1_max - w1) / (3/2))``,
    beyond it.

    Either way a reachable ``w`` is returned unchanged (so the map is idempotent).
    ``(..., 2)``.
    """
    if priority not in PRIORITIES:
        raise ValueError(f"priority must be one of {PRIORITIES}, got {priority!r}")
    w = jnp.asarray(w)
    a_max = max_amplitude**2
    b = max_bias
    if priority == "w1":
        c = 3.0 - 1.5 * b * b
        w1_max = a_max * (3.0 - 0.375 * a_max)
        w1_corner = a_max * (c - 0.375 * a_max)
        w1 = jnp.clip(w[..., 0], 0.0, w1_max)
        s = (c - jnp.sqrt(jnp.maximum(c * c - 1.5 * w1, 0.0))) / 0.75
        edge = max_amplitude * jnp.sqrt(jnp.maximum(w1_max - w1, 0.0) / 1.5)
        w2_max = jnp.where(w1 <= w1_corner, b * s, edge)
        return jnp.stack([w1, jnp.clip(w[..., 1], -w2_max, w2_max)], axis=-1)
    w2 = jnp.clip(w[..., 1], -a_max * b, a_max * b)
    lo = jnp.abs(w2) / b
    w1_lo = lo * (3.0 - 1.5 * b * b - 0.375 * lo)
    w1_hi = a_max * (3.0 - 0.375 * a_max) - 1.5 * w2 * w2 / a_max
    w1 = jnp.clip(w[..., 0], w1_lo, w1_hi)
    return jnp.stack([w1, w2], axis=-1)


def physical_inputs(
    w: jax.Array,
    max_amplitude: float = MAX_AMPLITUDE,
    max_bias: float = MAX_BIAS,
    priority: str = "w2",
) -> tuple[jax.Array, jax.Array]:
    """Amplitude and bias ``(alpha_a, alpha_0)`` (rad) that realise virtual inputs ``w``.

    ``w`` is first moved to the closest reachable point by
    [`project_virtual_inputs`][asap.models.robotic_fish.project_virtual_inputs] (by default ``w2``
    clipped to its bound, then ``w1`` to the interval reachable at that ``w2``; ``priority="w1"``
    the other way round), so the result always lies in ``[0, max_amplitude] x [-max_bias,
    max_bias]``, and inverts [`virtual_inputs`][asap.models.robotic_fish.virtual_inputs] exactly
    where ``w`` is reachable. At ``w = 0`` the bias is 0. Jittable; ``w`` is ``(..., 2)``.
    """
    wp = project_virtual_inputs(w, max_amplitude, max_bias, priority)
    w1, w2 = wp[..., 0], wp[..., 1]
    lo = jnp.abs(w2) / max_bias
    hi = jnp.full_like(w1, max_amplitude**2)
    a = _amplitude_sq(w1, w2, lo, hi)
    alpha_0 = jnp.where(a > 0.0, w2 / jnp.where(a > 0.0, a, 1.0), 0.0)
    return jnp.sqrt(a), jnp.clip(alpha_0, -max_bias, max_bias)


# ---------------------------------------------------------------------------- factory
def robotic_fish(
    params: Mapping[str, float] | Sequence[float] | None = None,
    omega_a: float = OMEGA_A_STUDY,
    *,
    max_amplitude: float = MAX_AMPLITUDE,
    max_bias: float = MAX_BIAS,
    name: str = "robotic_fish",
) -> System:
    """The robotic fish (30)-(35) as a control-affine [`System`][asap.system.System].

    Parameters
    ----------
    params:
        The eleven lumps (36)-(38), a mapping with the keys of `LUMPED_NAMES` or a
        sequence in that order. ``None``: `FISH_LUMPED_PARAMS`, identified from the
        real runs (recorded at ``omega_a = 2 pi``).
    omega_a:
        Flapping frequency (rad/s); the paper's study uses ``3 pi / 2``. The input gains
        are ``theta_i4 omega_a^2`` and ``theta33 omega_a^2``.
    max_amplitude, max_bias:
        Tail limits (rad), used for the box on ``w``
        ([`virtual_input_bounds`][asap.models.robotic_fish.virtual_input_bounds]);
        map a controller's ``w`` back with
        [`physical_inputs`][asap.models.robotic_fish.physical_inputs].
    name:
        A label for results.

    Returns
    -------
    System
        State ``(x, y, psi, v1, v2, omega)``, inputs ``(w1, w2)``.
    """
    if params is None:
        params = FISH_LUMPED_PARAMS
    if isinstance(params, Mapping):
        unknown = set(params) - set(LUMPED_NAMES)
        missing = [k for k in LUMPED_NAMES if k not in params]
        if unknown or missing:
            raise KeyError(
                f"params must have the keys {LUMPED_NAMES}; missing {missing}, "
                f"unknown {sorted(unknown)}"
            )
        params = [params[k] for k in LUMPED_NAMES]
    theta = as_vector("params", params, len(LUMPED_NAMES))
    omega_a = as_positive("omega_a", omega_a)
    bounds = virtual_input_bounds(max_amplitude, max_bias)

    def dynamics(x, w, th):
        return fish_dynamics(x, w, th, omega_a)

    return System(
        dynamics,
        n_states=6,
        n_inputs=2,
        params=dict(zip(LUMPED_NAMES, theta.tolist(), strict=True)),
        state_names=STATE_NAMES,
        input_names=INPUT_NAMES,
        input_bounds=bounds,
        name=name,
        state_scale=(1.0, 1.0, np.pi, 0.1, 0.05, 0.5),
    )
