"""What every parameter-error study must write (shared by the studies' tests)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

from asap.simulation import SimulationResult


def assert_complete_outputs(out, summary, *, files, figures, n_runs, oracle_samples):
    """Files non-empty, figures valid PNG and SVG, ``n_runs`` loadable runs, the oracle's
    ``oracle_samples`` states long, and no temporary file left behind."""
    base = ("metrics.json", "metrics.csv", "summary.md", "config.json", "timing.json")
    for name in (*base, *files):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for stem in figures:
        png, svg = out / f"{stem}.png", out / f"{stem}.svg"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", stem
        assert ET.parse(svg).getroot().tag.endswith("svg"), stem
    runs = sorted(p.name for p in (out / "runs").glob("*.npz"))
    assert len(runs) == n_runs
    loaded = SimulationResult.load(out / "runs" / "sac2_oracle.npz")
    assert loaded.state.shape == (oracle_samples, 6) and loaded.meta["variant"] == "oracle"
    assert not list(out.rglob(".*"))  # no temporary files left behind
    assert set(summary["files"]) >= {"metrics.json", "metrics.csv", "summary.md"}
