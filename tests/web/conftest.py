"""Browser fixtures: one headless Chromium per test module, screenshots into the artefacts folder
(``BP_ARTEFACTS`` or ``tmp/artefacts`` in the checkout)."""
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent / "inference"))  # fakes.py, shared with those tests

from browser import Browser, find_chromium  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent.parent


@pytest.fixture(scope="module")
def browser():
    why = find_chromium()
    if why:
        pytest.skip(why)
    b = Browser.open()
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="session")
def artefacts() -> Path:
    path = Path(os.environ.get("BP_ARTEFACTS") or ROOT / "tmp" / "artefacts")
    path.mkdir(parents=True, exist_ok=True)
    return path
