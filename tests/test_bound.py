"""The physical bound against independent references: the known figures of the paper move,
a continuous-time bang-bang computed with scipy's Radau (``reference.bang_bang_time``), and
the real plant driven by the bound's own voltages. Feasibility is judged against it."""

from __future__ import annotations

import pytest
from reference import bang_bang_time

from drivers.plant import Limits, PlantParams
from hil.bench.runner import RunOptions, run_scenario
from hil.config import load_bench, load_scenario
from hil.control.bound import minimum_time

X0 = (0.1, 0.0, 2.5)


@pytest.mark.parametrize(("supply", "known"), [(24.0, 3.78), (48.0, 1.81)])
def test_the_bound_of_the_paper_move_is_the_known_figure(supply, known):
    bound = minimum_time(PlantParams(), Limits(supply_voltage=supply), X0, 0.0, 1e-3)
    assert bound is not None
    assert bound.time_s == pytest.approx(known, rel=5e-3)
    # The bound's own voltages bring the real plant (stick-slip included) to the target at rest.
    assert bound.end_error_m < 20e-6 and abs(bound.end_speed) < 1e-4
    assert max(abs(bound.voltages)) <= supply + 1e-9


@pytest.mark.parametrize("supply", [24.0, 48.0, 100.0])
def test_the_bound_agrees_with_a_continuous_bang_bang(supply):
    """On the 1 kHz grid the bound can be later than the continuous optimum by a period or two
    (the switch and the stop fall between grid points), never earlier by more than one."""
    bound = minimum_time(PlantParams(), Limits(supply_voltage=supply), X0, 0.0, 1e-3)
    continuous = bang_bang_time(supply, X0[0], X0[2], 0.0)
    assert bound is not None
    assert continuous - 1e-3 <= bound.time_s <= continuous + 3e-3


def test_feasibility_is_above_the_bound_and_the_same_from_every_paper_scenario(tmp_path):
    bench = load_bench()
    figures = set()
    for name in ("paper-tf2", "paper-tf2.5", "paper-tf3"):
        m = run_scenario(load_scenario(name, bench), RunOptions(out=tmp_path / name, record=False)).metrics
        move = m["moves"][0]
        # The bound is arrival exactly at rest; feasibility allows the 0.5 mm tolerance, which
        # at the move's top speed is worth at most a few periods.
        assert move["min_feasible_tf_s"] >= move["min_time_bound_s"] - 0.01
        assert m["tf_ratio_to_bound"] == pytest.approx(move["tf_s"] / move["min_time_bound_s"])
        assert "scan from the physical bound" in move["min_feasible_tf_method"]
        figures.add((move["min_feasible_tf_s"], move["min_time_bound_s"]))
    assert len(figures) == 1


@pytest.mark.parametrize("offset", [-40, -3, -1, 0, 1, 2, 25])
def test_a_guessed_horizon_gives_the_same_bound(offset):
    """The guess (a similar move's answer) only shortens the search: the bound is the same."""
    p, limits, dt = PlantParams(), Limits(supply_voltage=100.0), 1e-3
    x0, target = (0.08, 0.0, 0.0), 0.03
    plain = minimum_time(p, limits, x0, target, dt)
    assert plain is not None
    guessed = minimum_time(p, limits, x0, target, dt, guess=round(plain.time_s / dt) + offset)
    assert guessed is not None and guessed.time_s == plain.time_s
