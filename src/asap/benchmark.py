"""Timing of controller cycles after compilation (used by ``benchmarks/`` and ``asap bench``)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_vector


def time_cycle(controller, t: float, x, theta=None, repeats: int = 300) -> dict[str, float]:
    """Compile one cycle of ``controller`` at ``(t, x)``, then time ``repeats`` calls.

    Returns the compile time (s) and the median and 95th percentile of a cycle (ms).
    Works for anything with ``init_state`` and a pure ``cycle`` (SAC, AdaptiveSAC).
    """
    x = jnp.asarray(as_vector("x", x, controller.system.n_states))
    t = jnp.asarray(float(t))
    state = controller.init_state(theta)
    cycle = jax.jit(controller.cycle)
    start = time.perf_counter()
    jax.block_until_ready(cycle(state, t, x))
    compile_s = time.perf_counter() - start
    samples = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(cycle(state, t, x))
        samples[i] = time.perf_counter() - start
    ms = samples * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "compile_s": float(compile_s),
    }
