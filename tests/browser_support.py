"""Headless Chromium for the page tests: skipped without it, required in CI (NGPKIT_REQUIRE_BROWSER),
and the GLB viewer helpers of scripts/glb_browser_check.py."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def require_browser() -> None:
    """Skip the test without Chromium, chromedriver and selenium; fail it instead where CI needs them."""
    from test_viewer import browser_missing_reason

    reason = browser_missing_reason()
    if reason:
        (pytest.fail if os.environ.get("NGPKIT_REQUIRE_BROWSER") else pytest.skip)(
            f"{reason} (NGPKIT_REQUIRE_BROWSER={os.environ.get('NGPKIT_REQUIRE_BROWSER', '')})")


def glb_check():
    """scripts/glb_browser_check.py as a module."""
    if str(SCRIPTS) not in sys.path:
        sys.path.insert(0, str(SCRIPTS))
    import glb_browser_check

    return glb_browser_check
