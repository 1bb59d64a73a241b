"""Shared pytest setup: make the flat top-level modules importable and keep tests on CPU, float32, seeded.

One intra-op thread for the whole session, set at import so module-scope fixtures get it too: the test models are
tiny, and on a busy 2-core machine a second spinning OpenMP thread made training steps 20-60x slower (measured:
10 tiny training steps took 26-68 s with 2 threads, about 1 s with 1).
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
# Reference data vendored into the repository (each folder/file has its provenance in tests/fixtures/README.md).
FIXTURES = os.path.join(ROOT, "tests", "fixtures")
ASSETS = os.path.join(ROOT, "assets")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(1)          # a test that changed it does not leak into the next one
    yield


def refused(capsys, fn, *args):
    """fn(*args) must refuse as the CLIs do (README "Safety and failure behaviour"): exit code 2 and ONE line on
    stderr, which is returned."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        fn(*args)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (e.value.code, err)
    return err
