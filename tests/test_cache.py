"""The on-disk cache of results (drivers.cache): a result is computed once per inputs and
code, read back equal, and a cache that cannot be used costs time, never a result."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from helpers import MOVE_SCENARIO, run_hil

from drivers import cache


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("HIL_CACHE_DIR", str(folder))
    return folder


def counting(value):
    calls = []

    def compute():
        calls.append(1)
        return value

    return compute, calls


def test_a_result_is_computed_once_per_inputs(cache_dir):
    compute, calls = counting({"J": 1.5})
    assert cache.cached("analysis", ("move", 0.1), compute) == {"J": 1.5}
    assert cache.cached("analysis", ("move", 0.1), compute) == {"J": 1.5}
    assert len(calls) == 1
    other, other_calls = counting({"J": 2.5})
    assert cache.cached("analysis", ("move", 0.2), other) == {"J": 2.5}
    assert len(other_calls) == 1
    assert len(list((cache_dir / "analysis").glob("*.pickle"))) == 2


def test_other_code_is_another_key(cache_dir, monkeypatch):
    compute, calls = counting(1)
    cache.cached("analysis", "same", compute)
    monkeypatch.setattr(cache, "code_fingerprint", lambda: "an edited checkout")
    cache.cached("analysis", "same", compute)
    assert len(calls) == 2


def test_a_damaged_entry_is_computed_again(cache_dir):
    compute, calls = counting([1, 2])
    cache.cached("analysis", "k", compute)
    (entry,) = (cache_dir / "analysis").glob("*.pickle")
    entry.write_bytes(b"\x80\x04 not a pickle")
    assert cache.cached("analysis", "k", compute) == [1, 2]
    assert len(calls) == 2


def test_an_unwritable_cache_still_returns_results(tmp_path, monkeypatch):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
    monkeypatch.setenv("HIL_CACHE_DIR", str(folder / "cache"))
    try:
        compute, _ = counting(3)
        assert cache.cached("analysis", "k", compute) == 3
        if os.geteuid() != 0:  # (root writes anyway)
            assert not (folder / "cache").exists()
    finally:
        folder.chmod(stat.S_IRWXU)


def test_an_empty_setting_turns_it_off(monkeypatch):
    monkeypatch.setenv("HIL_CACHE_DIR", "")
    compute, calls = counting(4)
    cache.cached("analysis", "k", compute)
    cache.cached("analysis", "k", compute)
    assert len(calls) == 2 and cache.cache_dir() is None


ANALYSIS = ("optimal_cost_j", "min_time_bound_s", "min_feasible_tf_s", "nominal_final_error_m", "tf_feasible")


def test_a_cached_analysis_is_the_computed_one(tmp_path):
    """The same move run three times: computed without a cache, then computed into one, then
    read from it; the three runs' analyses are equal to the last bit."""
    (tmp_path / "move.toml").write_text(MOVE_SCENARIO)
    moves = []
    for n, setting in enumerate(("", str(tmp_path / "cache"), str(tmp_path / "cache"))):
        run = run_hil(
            "run", "move.toml", "--no-record", "--out", f"r{n}", cwd=tmp_path, env={"HIL_CACHE_DIR": setting}
        )
        assert run.returncode == 0, run.stderr
        metrics = json.loads((tmp_path / f"r{n}" / "metrics.json").read_text())
        moves.append([{k: m[k] for k in ANALYSIS} for m in metrics["moves"]])
    assert moves[0] == moves[1] == moves[2]
    assert moves[0][0]["optimal_cost_j"] is not None
    assert list((tmp_path / "cache" / "analysis").glob("*.pickle"))


def test_a_bound_is_computed_once_whatever_its_guess(cache_dir, monkeypatch):
    """A scenario's ``tf = "min"`` and its analysis (which guesses from a similar move) ask for
    one bound: computed once, and the guessed search finds the same one."""
    from hil.config import load_bench
    from hil.control import bound

    b = load_bench(None)
    args = (b.plant, b.limits, (0.0, 0.0, 0.0), 0.05, b.loop.dt, b.substeps)
    searches = []
    real = bound._minimum_time
    monkeypatch.setattr(bound, "_minimum_time", lambda *a: searches.append(a[-1]) or real(*a))
    first = bound.minimum_time(*args)
    guess = round(first.time_s / b.loop.dt) + 7
    again = bound.minimum_time(*args, guess=guess)
    assert searches == [None] and again.time_s == first.time_s
    np.testing.assert_array_equal(again.voltages, first.voltages)
    monkeypatch.setenv("HIL_CACHE_DIR", "")  # (searched from the guess)
    assert bound.minimum_time(*args, guess=guess).time_s == first.time_s
    assert searches == [None, guess]


def test_fast_sdres_riccati_table_is_solved_once_and_read_back_equal(cache_dir, monkeypatch):
    """The backward DRE solve of a fast-SDRE design (~40 ms of a ``hil run``) is stored: a
    second design of the same plant reads it, and its gains are those of the solve itself."""
    from hil.config import load_bench
    from hil.control import make_controller
    from hil.control.controllers import fast_sdre

    original, solves = fast_sdre.dre_backward, []

    def solve(*args):
        solves.append(args)
        return original(*args)

    monkeypatch.setattr(fast_sdre, "dre_backward", solve)
    bench = load_bench()

    def design():
        return make_controller("fast-sdre", bench.plant, bench.controller, bench.loop.dt, 3.0, bench.limits)

    first, second = design(), design()
    assert len(solves) == 1 and len(list((cache_dir / "riccati").glob("*.pickle"))) == 1
    K_final = first.terminal_condition(np.zeros(3))
    direct = original(first.sdc.A1, first.G, first.weights.Q, K_final, 3.0, bench.loop.dt)
    expected = np.einsum("j,tjk->tk", first.Rinv_BT[0], direct)
    np.testing.assert_array_equal(np.array(second.gain_table(K_final, 3.0)), expected)
