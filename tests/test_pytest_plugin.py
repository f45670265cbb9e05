"""The pytest plugin (entry point ``pytest11``): scenario files as items, ``hil_run``, markers,
and what -k, --junitxml, pytest-rerunfailures and pytest-html make of them, in a pytest of its
own (``pytester``, a subprocess)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest
from helpers import MOVE_SCENARIO

MOVE = (
    MOVE_SCENARIO
    + """
[criteria]
final_error_max = { limit = 1e-3, requirements = ["SPR-101"] }
"""
)
#: The same move held to an impossible limit (it fails every time).
MISS = MOVE.replace("limit = 1e-3", "limit = 1e-9")

USER_TEST = """
import pytest

def test_my_move_arrives(hil_run):
    run = hil_run("scenario_move.toml", controller="friction-lqr", duration=1.8)
    assert run.passed, run.failures
    assert run.measurements["final error at t_f"]["value"] < 0.3e-3
    assert run.metrics["controller"] == "friction-lqr" and run.trace["t"][-1] == pytest.approx(1.8)

@pytest.mark.hil(controller="lqr")
def test_marked(hil_run):
    assert hil_run("scenario_move.toml", limits={"supply_voltage": 48.0}).metrics["controller"] == "lqr"
"""


@pytest.fixture
def project(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makefile(".toml", scenario_move=MOVE, scenario_miss=MISS)
    pytester.makepyfile(test_user=USER_TEST)
    return pytester


def properties(path) -> dict[str, dict[str, str]]:
    root = ET.parse(path).getroot()
    return {
        case.get("name"): {p.get("name"): p.get("value") for p in case.iter("property")}
        for case in root.iter("testcase")
    }


def test_scenario_files_and_python_tests_with_junit_properties_and_k(project):
    result = project.runpytest_subprocess("-p", "no:cacheprovider", "--junitxml=j.xml", "-k", "not miss")
    result.assert_outcomes(passed=3, deselected=1)
    props = properties(project.path / "j.xml")
    move = props["scenario_move"]
    assert move["verdict"] == "PASS" and move["requirements"] == "SPR-101"
    assert move["measurement:final error at t_f"].endswith("(PASS; limit <= 0.001 m)")
    assert props["test_my_move_arrives"]["controller"] == "friction-lqr"
    assert props["test_marked"]["controller"] == "lqr"


def test_a_failing_scenario_is_its_failed_measurement_and_reruns(project):
    result = project.runpytest_subprocess("-p", "no:cacheprovider", "-k", "miss", "--reruns", "1")
    outcomes = result.parseoutcomes()  # (assert_outcomes knows no reruns)
    assert outcomes["failed"] == 1 and outcomes["rerun"] == 1 and outcomes["deselected"] == 3, outcomes
    result.stdout.fnmatch_lines(["*final error at t_f: * m (limit <= 1e-09 m) [[]SPR-101[]]*"])
    assert "Traceback" not in result.stdout.str()


def test_pytest_html_and_markers(project):
    result = project.runpytest_subprocess(
        "-p", "no:cacheprovider", "-m", "hil_sim and not realtime", "--html=r.html", "--self-contained-html"
    )
    result.assert_outcomes(passed=1, failed=1, deselected=2)  # the two scenario files, not the Python tests
    html = (project.path / "r.html").read_text()
    assert "scenario_move" in html and "scenario_miss" in html


def test_a_bad_scenario_file_is_one_line(pytester):
    pytester.makefile(".toml", scenario_bad=MOVE.replace("[criteria]", "[criteria]\nfinal_eror_max = 1.0"))
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*criteria.final_eror_max: unknown key; did you mean 'final_error_max'?*"])
    assert "Traceback" not in result.stdout.str()


#: The move with a marginal band on its final error that it lands in (PASS with a margin of 1 mm,
#: MARGINAL above 1 um).
MARGINAL_MOVE = MOVE.replace("limit = 1e-3", "limit = 1e-3, marginal_high = 1e-6")
MARGINAL_TEST = """
def test_a_marginal_move(hil_run):
    run = hil_run("scenario_marginal.toml")
    assert run.verdict == "MARGINAL" and run.passed

def test_a_failing_move_says_only_what_failed(hil_run):
    run = hil_run("scenario_marginal.toml", criteria={"final_error_max": 1e-9})
    assert run.passed, run.failures
"""


@pytest.fixture
def marginal(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makefile(".toml", scenario_marginal=MARGINAL_MOVE)
    pytester.makepyfile(test_marginal=MARGINAL_TEST)
    return pytester


def test_marginal_shows_on_the_terminal_and_in_junit_and_fails_when_asked(marginal):
    """MARGINAL and its band everywhere a verdict is: the terminal (``-v``), the JUnit property;
    ``--hil-marginal=fail`` fails a MARGINAL item; a failure prints its lines, not the result."""
    result = marginal.runpytest_subprocess("-p", "no:cacheprovider", "-v", "--junitxml=j.xml", "-m", "hil")
    result.stdout.fnmatch_lines(["*scenario_marginal*MARGINAL*", "*test_a_marginal_move MARGINAL*"])
    outcomes = result.parseoutcomes()
    assert outcomes.get("failed") == 1 and outcomes.get("marginal") == 2, outcomes  # (-m hil: both tests)
    props = properties(marginal.path / "j.xml")
    final = props["scenario_marginal"]["measurement:final error at t_f"]
    assert "(MARGINAL; limit <= 0.001 m, marginal above 1e-06 m)" in final, final
    failure = (
        ET.parse(marginal.path / "j.xml")
        .getroot()
        .find(".//testcase[@name='test_a_failing_move_says_only_what_failed']/failure")
    )
    assert failure is not None and len(failure.get("message", "")) < 400, failure.get("message")
    assert "trace" not in failure.get("message", "") and "<HilResult FAIL" in failure.get("message", "")
    strict = marginal.runpytest_subprocess(
        "-p", "no:cacheprovider", "--hil-marginal=fail", "-k", "a_marginal_move or scenario_marginal"
    )
    strict.assert_outcomes(failed=2)
    strict.stdout.fnmatch_lines(["*MARGINAL (--hil-marginal=fail)*"])


def test_run_folders_are_kept_where_asked(marginal, tmp_path):
    keep = tmp_path / "evidence"
    result = marginal.runpytest_subprocess(
        "-p", "no:cacheprovider", f"--hil-keep={keep}", "-k", "a_marginal_move"
    )
    assert result.parseoutcomes() == {"marginal": 1, "deselected": 2}  # (a MARGINAL pass)
    assert (keep / "test_a_marginal_move" / "scenario_marginal-0" / "metrics.json").is_file()


def test_a_scenario_whose_design_fails_is_one_line_with_its_file(pytester):
    """A controller design that fails (an indefinite Q) in a scenario item: one line naming the
    file, not a 1,019-line traceback."""
    bad = MOVE + '\n[controller]\nQ = [0, -1.0, "R"]\n'
    pytester.makefile(".toml", scenario_design=bad)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(failed=1)
    assert "Traceback" not in result.stdout.str()
    result.stdout.fnmatch_lines(["*scenario_design.toml: *"])
