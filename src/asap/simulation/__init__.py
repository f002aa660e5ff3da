"""Closed-loop simulation: a controller against a plant with its own (true) parameters.

:func:`simulate` runs one closed loop (timed cycle by cycle, or compiled whole);
:func:`simulate_batch` runs many in one compiled, ``vmap``-ed program; both return
:class:`SimulationResult`, which saves, loads, exports to CSV and plots.

Modules: :mod:`~asap.simulation.plant` (the true system over one sample),
:mod:`~asap.simulation.closed_loop` (one run), :mod:`~asap.simulation.batch` (many) and
:mod:`~asap.simulation.result` (what a run returns).
"""

from asap.simulation.batch import simulate_batch
from asap.simulation.closed_loop import (
    closed_loop,
    closed_loop_steps,
    initial_carry,
    simulate,
)
from asap.simulation.plant import plant_step
from asap.simulation.result import Divergence, ResultFileError, SimulationResult, build_result

__all__ = [
    "Divergence",
    "ResultFileError",
    "SimulationResult",
    "build_result",
    "closed_loop",
    "closed_loop_steps",
    "initial_carry",
    "plant_step",
    "simulate",
    "simulate_batch",
]
