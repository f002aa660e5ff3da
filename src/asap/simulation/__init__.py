"""Closed-loop simulation: a controller against a plant with its own (true) parameters.

[`simulate`][asap.simulation.closed_loop.simulate] runs one closed loop (timed cycle by cycle, or
compiled whole); [`simulate_batch`][asap.simulation.batch.simulate_batch] runs many in one compiled,
``vmap``-ed program; both return [`SimulationResult`][asap.simulation.result.SimulationResult],
which saves, loads, exports to CSV and plots.

The plant is an asap [`System`][asap.system.System] or a
[`DiscretePlant`][asap.simulation.plant.DiscretePlant], a discrete-time step function.

Modules: [`plant`][asap.simulation.plant] (the true system over one sample),
[`closed_loop`][asap.simulation.closed_loop] (one run), [`batch`][asap.simulation.batch] (many) and
[`result`][asap.simulation.result] (what a run returns).
"""

from asap.simulation.batch import simulate_batch
from asap.simulation.closed_loop import (
    closed_loop,
    closed_loop_steps,
    initial_carry,
    simulate,
)
from asap.simulation.plant import DiscretePlant, chord_cost, plant_step
from asap.simulation.result import Divergence, ResultFileError, SimulationResult, build_result

__all__ = [
    "DiscretePlant",
    "Divergence",
    "ResultFileError",
    "SimulationResult",
    "build_result",
    "chord_cost",
    "closed_loop",
    "closed_loop_steps",
    "initial_carry",
    "plant_step",
    "simulate",
    "simulate_batch",
]
