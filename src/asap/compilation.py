"""How controller programs are compiled for the CPU: the XLA options, and why.

A controller cycle is about a thousand small kernels (the sequential prediction and
candidate loops) and a few batched derivative passes over the ``4 N`` RK4 stage
points. XLA's CPU defaults are tuned for large arrays; three of them cost more than
they save at these sizes (measured on this project's 2-core machine, jax 0.10, the
second-order glider cycle and its closed loop; the README gives the figures):

* ``xla_cpu_use_fusion_emitters``: the newer fusion emitters compile the cycle in
  about 1.5 times the time at the same speed, so they are off;
* ``xla_cpu_experimental_ynn_fusion_type``: XLA hands small reductions (the
  broadcast-and-sum products of :mod:`asap._linalg`) to YNNPACK, whose call costs
  several times the arithmetic; the empty list keeps them in XLA's own kernels;
* ``xla_disable_hlo_passes = cpu-parallel-task-assigner``: that pass splits a kernel
  over 120 stage points across two threads, and the hand-off costs more than the
  kernel.

:func:`jit` is ``jax.jit`` with these options; every compiled controller program
(:meth:`asap.SAC.plan`, :meth:`asap.SAC.step`, closed-loop simulation, the studies
and the benchmark) goes through it or passes :data:`COMPILER_OPTIONS`. The options
are XLA debug options that other backends ignore.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

COMPILER_OPTIONS: dict[str, Any] = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_disable_hlo_passes": "cpu-parallel-task-assigner",
}
"""The XLA options every compiled controller program uses (see the module notes)."""


def jit(fun: Callable, **kwargs) -> Callable:
    """``jax.jit(fun, **kwargs)`` compiled with :data:`COMPILER_OPTIONS`."""
    return jax.jit(fun, compiler_options=dict(COMPILER_OPTIONS), **kwargs)
