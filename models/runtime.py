"""How torch runs in a trajcast process: its thread count, set once by each entry point that uses torch.

``$TRAJCAST_TORCH_THREADS`` (default 1) is torch's intra-op thread count. The models are tiny, so a
second thread buys little; and when the cores are busy (two trainings at once, or the simulator's
numba threads), torch's waiting worker threads made one quick LSTM training take 290 s instead of
3 s (measured on this project's 2-core machine). torch is imported only when this is called.
"""

from __future__ import annotations

import os

from trajcast.errors import TrajcastError

TORCH_THREADS_ENV = "TRAJCAST_TORCH_THREADS"
DEFAULT_TORCH_THREADS = 1


def torch_threads() -> int:
    """The intra-op thread count from ``$TRAJCAST_TORCH_THREADS``; TrajcastError unless a positive integer."""
    raw = os.environ.get(TORCH_THREADS_ENV, str(DEFAULT_TORCH_THREADS))
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise TrajcastError(f"{TORCH_THREADS_ENV} must be a positive integer, got {raw!r}")
    return n


def configure_torch() -> None:
    """Set torch's intra-op threads to :func:`torch_threads` (the model commands, ``serve``, ``demo``,
    the benchmarks that run models)."""
    n = torch_threads()
    import torch

    torch.set_num_threads(n)
