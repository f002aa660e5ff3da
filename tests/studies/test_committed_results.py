"""The studies reproduce their committed result files (``benchmarks/results/``).

The full studies take minutes; here the oracle and the uniform-error adaptive runs of
each are re-run over their whole length (one batch per study) and compared with the
committed ``metrics.json``. These runs converge rather than wander, so their figures
repeat to round-off whatever the batch they run in; the non-adaptive runs of the
mixed-sign patterns are chaotic over 400 s, and the design notes give how far
round-off moves them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from asap.studies.cases import make_cases
from asap.studies.metrics import run_metrics
from asap.studies.registry import get_study
from asap.studies.runner import run_order

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"
COMPARED = ("rmse_position_m", "max_position_error_m", "final_param_rel_error",
            "tracking_cost")


def committed(name: str) -> list[dict]:
    return json.loads((RESULTS / name / "metrics.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["glider", "fish"])
def test_oracle_and_uniform_adaptive_runs_match_the_committed_results(name):
    study = get_study(name)
    spec = study.spec(oracle_starts=False) if name == "fish" else study.spec()
    config = study.config()
    cases = [c for c in make_cases(spec.theta_star, config)
             if c.variant == "oracle" or (c.variant == "adaptive" and c.seed is None)]
    record = run_order(spec, config, 2, cases)
    rows = committed(name)
    for case, result in zip(record.cases, record.results, strict=True):
        new = run_metrics(spec, config, case, result, 2)
        (old,) = [r for r in rows if r["controller"] == "sac2" and r["variant"] == case.variant
                  and r["pattern"] == case.pattern and math.isclose(r["zeta"], case.zeta)]
        for key in COMPARED:
            assert new[key] == pytest.approx(old[key], rel=1e-6, abs=1e-12), (case.label, key)
        assert new["diverged"] == old["diverged"]
        assert np.isclose(new["duration_s"], old["duration_s"])
