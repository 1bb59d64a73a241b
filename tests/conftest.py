"""Shared pytest setup: make the flat top-level modules importable and keep tests on CPU, float32, seeded."""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
SHARED = os.path.join(os.path.dirname(ROOT), "shared")

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _seed_and_threads():
    import torch
    torch.manual_seed(0)
    # One intra-op thread: deterministic, and 2 threads were measured 20-60x slower on a busy 2-core box.
    torch.set_num_threads(1)
    yield
