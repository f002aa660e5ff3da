"""Baselines to compare single-action control against.

* [`NMPC`][asap.baselines.nmpc.NMPC]: nonlinear model predictive control with CasADi and IPOPT (RK4
  multiple shooting, warm-started, optional input rate constraints, the model parameters as a
  solver parameter so that a certainty-equivalent adaptive variant needs no rebuild).
* [`run_nmpc`][asap.baselines.nmpc.run_nmpc]: its closed loop, with the plant integration of
  [`asap.simulate`][asap.simulation.closed_loop.simulate], returning a
  [`SimulationResult`][asap.simulation.result.SimulationResult].

CasADi is an optional dependency (``pip install 'asap[baselines]'``); it is imported
only when an NMPC is built, so importing this package does not need it.
"""

from asap.baselines.nmpc import (
    NMPC,
    NMPCInfo,
    NMPCSolution,
    casadi_dynamics,
    fish_dynamics_casadi,
    fish_tail_dynamics_casadi,
    glider_dynamics_casadi,
    run_nmpc,
)

__all__ = [
    "NMPC",
    "NMPCInfo",
    "NMPCSolution",
    "casadi_dynamics",
    "fish_dynamics_casadi",
    "fish_tail_dynamics_casadi",
    "glider_dynamics_casadi",
    "run_nmpc",
]
