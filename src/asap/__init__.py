"""asap: Adaptive Single-Action Policies.

Second-order (and first-order) sequential action control of control-affine nonlinear
systems, with online estimation of parameters that enter the model linearly
(Ennasr et al., "Adaptive single action control policies for linearly parameterized
systems"). JAX in float64 throughout.
"""

import jax

jax.config.update("jax_enable_x64", True)

from asap.compilation import enable_single_kernel_loops  # noqa: E402

# before any computation starts JAX's backend, which fixes XLA's flags (asap.compilation)
enable_single_kernel_loops()

from asap.adaptive import AdaptiveSAC, simulate_variants  # noqa: E402
from asap.controller import SAC, Plan  # noqa: E402
from asap.cost import Cost, QuadraticTrackingCost  # noqa: E402
from asap.simulation import SimulationResult, simulate, simulate_batch  # noqa: E402
from asap.system import NotControlAffineError, System  # noqa: E402
from asap.version import __version__  # noqa: E402

__all__ = [
    "SAC",
    "__version__",
    "AdaptiveSAC",
    "Cost",
    "NotControlAffineError",
    "Plan",
    "QuadraticTrackingCost",
    "SimulationResult",
    "System",
    "simulate",
    "simulate_batch",
    "simulate_variants",
]
