"""Figures: plot_result (SimulationResult.plot) and the atomic PNG/SVG writer."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from asap.plotting import plot_result, pyplot, save_figure
from asap.simulation import SimulationResult


def synthetic_result(commanded: bool = False) -> SimulationResult:
    t = np.linspace(0.0, 2.0, 21)
    state = np.column_stack([np.sin(t), np.cos(t)])
    control = np.column_stack([np.sign(np.sin(5 * t[:-1]))])
    info = {"commanded_control": 2 * control} if commanded else {}
    return SimulationResult(
        time=t, state=state, control=control, reference=np.zeros_like(state),
        running_cost=np.zeros(t.size), cost_to_date=np.zeros(t.size),
        cycle_time=np.full(t.size - 1, 1e-3), state_names=("p", "q"), input_names=("u",),
        info=info, meta={"plant": "toy"},
    )


def test_plot_result_draws_states_references_and_controls(tmp_path):
    result = synthetic_result()
    fig = result.plot(tmp_path / "run.png")
    assert len(fig.axes) == 3  # two states and one control
    assert [ax.get_ylabel() for ax in fig.axes] == ["p", "q", "u"]
    assert len(fig.axes[0].lines) == 2  # the state and its reference
    assert (tmp_path / "run.png").read_bytes()[:4] == b"\x89PNG"
    pyplot().close(fig)
    fig = plot_result(synthetic_result(commanded=True))  # no path: nothing written
    assert len(fig.axes[2].lines) == 2  # commanded and applied
    pyplot().close(fig)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.png"]


def test_save_figure_writes_png_and_svg_atomically(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    written = save_figure(fig, tmp_path / "sub" / "figure.png")
    plt.close(fig)
    assert [p.name for p in written] == ["figure.png", "figure.svg"]
    assert ET.parse(tmp_path / "sub" / "figure.svg").getroot().tag.endswith("svg")
    assert not list((tmp_path / "sub").glob(".*"))
