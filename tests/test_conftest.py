"""The markers of tests/conftest.py are held true: an unmarked test that calls torch.compile or starts Ray fails.
Each check runs a small test file in a fresh interpreter, where neither has been imported yet."""

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

CONFTEST = (Path(__file__).parent / "conftest.py").read_text()
MARKERS = '[pytest]\nmarkers =\n    slow: slow\n    ray: ray\n    compile: compile\naddopts = --strict-markers\n'


@pytest.mark.slow
@pytest.mark.compile
def test_torch_compile_without_the_compile_marker_fails(pytester):
    pytester.makeconftest(CONFTEST)
    pytester.makeini(MARKERS)
    pytester.makepyfile("""
        import pytest
        import torch

        def test_unmarked():
            torch.compile(lambda x: x + 1)

        @pytest.mark.compile
        def test_marked():
            torch.compile(lambda x: x + 1)

        def test_eager():
            assert torch.ones(2).sum() == 2
    """)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=3, errors=1)
    result.stdout.fnmatch_lines(["*ERROR at teardown of test_unmarked*", "this test runs torch.compile: mark it @pytest.mark.compile"])


@pytest.mark.slow
def test_starting_ray_without_the_ray_marker_fails(pytester):
    pytester.makeconftest(CONFTEST)
    pytester.makeini(MARKERS)
    pytester.makepyfile("""
        import pytest

        def test_unmarked():
            import ray  # noqa: F401

        @pytest.mark.ray
        def test_marked():
            import ray  # noqa: F401
    """)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=2, errors=1)
    result.stdout.fnmatch_lines(["*ERROR at teardown of test_unmarked*", "this test starts Ray: mark it @pytest.mark.ray"])
