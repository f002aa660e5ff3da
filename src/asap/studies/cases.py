"""The runs of a parameter-error study: who starts from which parameters.

A study compares three controllers on the true plant, for each initial parameter error:
**adaptive** ([`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] from ``theta(0) = (1 + zeta) theta*``),
**non-adaptive** (the same wrong parameters, never updated) and the **oracle** (the true
parameters; one run, it has no error to vary). Errors are *uniform* (every parameter
scaled by ``1 + zeta``, the paper's ``(1 +- zeta) theta*``), *mixed* (each parameter
off by ``zeta`` in a random direction, one fixed pattern per seed) or *unknown* (each
parameter drawn log-uniformly within a factor of the truth: the paper's "completely
unknown" parameters).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec


@dataclass(frozen=True)
class Case:
    """One run of a study: which controller starts from which parameters."""

    variant: str
    zeta: float
    seed: int | None  # None: uniform error (or the oracle)
    theta0: np.ndarray = field(repr=False)
    start: str | None = None  # an oracle run from another initial state (oracle_starts)
    x0: np.ndarray | None = field(default=None, repr=False)  # None: config.x0
    unknown: bool = False  # theta(0) drawn within a factor (zeta) of the truth

    @property
    def pattern(self) -> str:
        if self.variant == "oracle":
            return "none"
        if self.unknown:
            return "unknown"
        return "uniform" if self.seed is None else "mixed"

    @property
    def label(self) -> str:
        if self.start is not None:
            return f"oracle_start_{self.start}"
        if self.variant == "oracle":
            return "oracle"
        if self.unknown:
            return f"{self.variant}_unknown_seed{self.seed}"
        tail = "uniform" if self.seed is None else f"seed{self.seed}"
        return f"{self.variant}_{zeta_label(self.zeta)}_{tail}"


def zeta_label(zeta: float) -> str:
    """``+50%`` style, for labels and file names (``p50``/``m50`` there)."""
    return f"{zeta * 100:+.0f}%"


def file_label(zeta: float) -> str:
    return ("p" if zeta >= 0 else "m") + f"{abs(zeta) * 100:.0f}"


def sign_pattern(p: int, seed: int, seed_base: int) -> np.ndarray:
    """The fixed random directions of mixed-sign pattern ``seed`` (``+-1`` each)."""
    rng = np.random.default_rng([seed_base, seed])
    return rng.choice(np.array([-1.0, 1.0]), size=p)


def unknown_start(theta_star: np.ndarray, factor: float, seed: int, seed_base: int):
    """Completely unknown parameters, draw ``seed``: ``theta*_j factor^u_j`` with ``u_j``
    uniform in ``[-1, 1]``, log-uniform within ``factor`` of the truth. A multiplicative
    draw keeps each sign: a positive mass, drag or inertia (lump) stays positive."""
    rng = np.random.default_rng([seed_base, 1_000_003, seed])
    return theta_star * factor ** rng.uniform(-1.0, 1.0, size=theta_star.size)


def make_cases(theta_star: np.ndarray, config: StudyConfig) -> list[Case]:
    """Oracle, then for each zeta the uniform and mixed errors, adaptive and not, then
    the completely unknown starts (``unknown_seeds``; their ``zeta`` is the factor).

    Mixed pattern ``s`` at ``zeta`` is ``theta*_j (1 + zeta sign_j)``: the patterns
    at ``+zeta`` and ``-zeta`` of one seed are mirror images.
    """
    theta_star = np.asarray(theta_star, dtype=np.float64)
    cases = [Case("oracle", 0.0, None, theta_star.copy())]
    grid = config.cases
    for zeta in grid.zetas:
        errors = [(None, np.ones_like(theta_star))] + [
            (s, sign_pattern(theta_star.size, s, grid.seed_base)) for s in range(grid.seeds)
        ]
        for seed, signs in errors:
            theta0 = theta_star * (1.0 + zeta * signs)
            for variant in ("adaptive", "non-adaptive"):
                cases.append(Case(variant, float(zeta), seed, theta0))
    for seed in range(grid.unknown_seeds):
        theta0 = unknown_start(theta_star, grid.unknown_factor, seed, grid.seed_base)
        for variant in ("adaptive", "non-adaptive"):
            cases.append(Case(variant, float(grid.unknown_factor), seed, theta0, unknown=True))
    return cases


def start_cases(spec: StudySpec) -> list[Case]:
    """The oracle from each of ``spec.oracle_starts`` (reported apart from the study)."""
    theta_star = spec.theta_star
    return [
        Case("oracle", 0.0, None, theta_star.copy(), start=name,
             x0=np.asarray(x0, dtype=np.float64))
        for name, x0 in spec.oracle_starts
    ]
