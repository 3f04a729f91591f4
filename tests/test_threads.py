"""rimeo_ppl.threads: library work on few threads, the caller's setting untouched."""

import pytest
import torch

from rimeo_ppl.threads import per_thread_setting, run_with_threads


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_work_runs_single_threaded_and_the_caller_keeps_its_setting(two_threads):
    if not per_thread_setting():
        pytest.skip("torch's parallel backend has a process-wide thread setting")
    assert run_with_threads(1, torch.get_num_threads) == 1
    assert torch.get_num_threads() == 2
    assert run_with_threads(None, torch.get_num_threads) == 2  # the caller's setting
    assert run_with_threads(4, torch.get_num_threads) == 2  # never more than the caller's


def test_errors_reach_the_caller(two_threads):
    def boom():
        raise ValueError("inside")

    with pytest.raises(ValueError, match="inside"):
        run_with_threads(1, boom)
    assert torch.get_num_threads() == 2
