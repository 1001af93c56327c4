"""The examples in the docstrings of the public geodesy and camera functions run, and say what they print.

They are the first thing a reader tries, so they are tested like the rest (doctest, through pytest: `make test`
runs them). A module's examples may not silently disappear either: each module keeps at least its count here.
"""

from __future__ import annotations

import doctest

import pytest

from geoloc import cameras, geodesy

# module -> the fewest examples (docstrings with a >>> session) it must keep
MODULES = {geodesy: 13, cameras: 6}


@pytest.mark.parametrize("module", list(MODULES), ids=lambda m: m.__name__)
def test_docstring_examples(module):
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = [t for t in finder.find(module, module.__name__) if t.examples]
    assert len(tests) >= MODULES[module], f"{module.__name__}: {len(tests)} docstrings with examples"
    for t in tests:
        runner.run(t)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {module.__name__} failed (above)"
