"""Tests use tiny networks: one intra-op thread is faster for them and keeps a shared 2-core machine usable.
The measured-rates cache of robustbench_rl.costs goes to a temporary file, not the user's cache.

The markers ``ray`` and ``compile`` are held true: a test without them that starts Ray or calls
torch.compile fails, so that ``-m "not ray and not compile"`` leaves out every test that needs them."""

import os
import sys
import tempfile

import pytest
import torch


def pytest_configure(config):
    torch.set_num_threads(1)
    os.environ.setdefault("ROBUSTBENCH_THREADS", "1")  # robustbench_rl.runtime.share_cores keeps it
    # as in the subprocesses the tests start: a run records the thread settings of its environment
    # (config.json's machine block), so a run resumed in one is the run the tests made in-process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ["ROBUSTBENCH_RATES"] = os.path.join(tempfile.mkdtemp(prefix="robustbench-rates-"), "rates.json")
    # the tests' own count of robustbench processes: not the jobs that share this machine
    os.environ["ROBUSTBENCH_REGISTRY"] = tempfile.mkdtemp(prefix="robustbench-procs-")


@pytest.fixture(autouse=True)
def unmarked_tests_neither_compile_nor_start_ray(request, monkeypatch):
    """Records torch.compile calls (passing them on) and the first import of Ray in a test without the marker.

    Ray counts from its import: the suite imports it only to start it. Once a marked test has imported it,
    later tests of the same session are not checked for it; a run that deselects ``ray`` checks them all."""
    marked = {m.name for m in request.node.iter_markers()}
    compiled = []
    if "compile" not in marked:
        real_compile = torch.compile

        def recording_compile(*args, **kwargs):
            compiled.append(True)
            return real_compile(*args, **kwargs)

        monkeypatch.setattr(torch, "compile", recording_compile)
    ray_was_imported = "ray" in sys.modules
    yield
    if compiled:
        pytest.fail("this test runs torch.compile: mark it @pytest.mark.compile", pytrace=False)
    if "ray" not in marked and not ray_was_imported and "ray" in sys.modules:
        pytest.fail("this test starts Ray: mark it @pytest.mark.ray", pytrace=False)


# SAC's and DR-SAC's tests by name: a compiled backend or step in the name runs torch.compile; the
# learning tests and the bf16 sample path take seconds each
COMPILE_IN_NAME = ("compiled",)
SLOW_IN_NAME = ("test_learns_the_best_action_of_a_contextual_bandit", "test_bf16_sample_path_keeps",
                "test_fast_backend_equals_the_reference")


def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.name not in ("test_sac_drsac.py", "test_fast_backend.py"):
            continue
        if any(word in item.nodeid for word in COMPILE_IN_NAME):
            item.add_marker(pytest.mark.compile)
        if any(word in item.nodeid for word in SLOW_IN_NAME):
            item.add_marker(pytest.mark.slow)
