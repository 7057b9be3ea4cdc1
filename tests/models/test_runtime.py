"""torch's thread count from $TRAJCAST_TORCH_THREADS, set by models.runtime.configure_torch."""

from __future__ import annotations

import pytest

from models.runtime import TORCH_THREADS_ENV, configure_torch, torch_threads
from trajcast.errors import TrajcastError


def test_one_thread_unless_told(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TORCH_THREADS_ENV, raising=False)
    assert torch_threads() == 1
    monkeypatch.setenv(TORCH_THREADS_ENV, "3")
    assert torch_threads() == 3


@pytest.mark.parametrize("raw", ["0", "-2", "two", ""])
def test_a_bad_count_is_a_domain_error_naming_the_variable(monkeypatch: pytest.MonkeyPatch, raw: str) -> None:
    monkeypatch.setenv(TORCH_THREADS_ENV, raw)
    with pytest.raises(TrajcastError, match=f"{TORCH_THREADS_ENV} must be a positive integer"):
        configure_torch()


def test_configure_torch_sets_the_intra_op_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    before = torch.get_num_threads()
    monkeypatch.setenv(TORCH_THREADS_ENV, "2")
    try:
        configure_torch()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
