"""Docstrings that document what they take, as python-control's ``docstrings_test.py`` checks:
every public function and class of the packages has one, and where it has a numpydoc
``Parameters`` section, that section names exactly the signature's parameters, each with its
type slot (``M : float``)."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import warnings
from collections.abc import Iterator

import pytest
from numpydoc.docscrape import ClassDoc, FunctionDoc

PACKAGES = ("drivers", "estimators", "hil")


def public_objects() -> Iterator[tuple[str, object]]:
    for package in PACKAGES:
        root = importlib.import_module(package)
        names = [package] + [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
        for name in names:
            if name.endswith("__main__"):
                continue
            module = importlib.import_module(name)
            for attr, obj in vars(module).items():
                if attr.startswith("_") or getattr(obj, "__module__", None) != name:
                    continue
                if inspect.isfunction(obj) or inspect.isclass(obj):
                    yield f"{name}.{attr}", obj


OBJECTS = sorted(public_objects(), key=lambda item: item[0])


@pytest.mark.parametrize(("name", "obj"), OBJECTS, ids=[n for n, _ in OBJECTS])
def test_public_objects_have_docstrings(name: str, obj: object) -> None:
    if inspect.isclass(obj) and (issubclass(obj, tuple) and hasattr(obj, "_fields")):
        return  # a NamedTuple's generated docstring
    assert inspect.getdoc(obj), f"{name} has no docstring"


def _documented(obj: object) -> list[tuple[str, str]]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpydoc warns on sections it does not know
        doc = ClassDoc(obj) if inspect.isclass(obj) else FunctionDoc(obj)
    names = []
    for p in doc["Parameters"]:
        for part in p.name.split(","):
            names.append((part.strip().lstrip("*"), p.type))
    return names


@pytest.mark.parametrize(("name", "obj"), OBJECTS, ids=[n for n, _ in OBJECTS])
def test_parameters_sections_match_the_signature(name: str, obj: object) -> None:
    documented = _documented(obj)
    if not documented:
        return
    if inspect.isclass(obj):
        # A protocol documents the call it describes; a class, its constructor.
        target = vars(obj).get("__call__") if getattr(obj, "_is_protocol", False) else obj.__init__
        if target is None:
            return
        signature = list(inspect.signature(target).parameters)[1:]  # less self
    else:
        signature = list(inspect.signature(obj).parameters)
    names = [n for n, _ in documented]
    assert sorted(names) == sorted(signature), f"{name}: documents {names}, takes {signature}"
    # "name : description." is a description where the type should be.
    untyped = [n for n, kind in documented if not kind or kind.endswith(".")]
    assert untyped == [], f"{name}: no type slot for {untyped}"


def test_no_table_cell_of_the_docs_splits_at_a_pipe_in_its_code():
    """A ``|`` in a code span of a Markdown table row ends the cell (GFM): the baseline row of
    signoff.md lost its end in the built HTML, and ``sphinx-build -W`` said nothing. Inside a
    table a pipe in code is written ``\\|``."""
    import re

    from helpers import ROOT

    bad = []
    for page in sorted((ROOT / "docs").glob("*.md")):
        for n, line in enumerate(page.read_text().splitlines(), 1):
            if line.startswith("|"):
                for span in re.findall(r"`[^`]*`", line):
                    if re.search(r"(?<!\\)\|", span):
                        bad.append(f"{page.name}:{n}: {span}")
    assert not bad, bad
