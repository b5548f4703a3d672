"""Fixtures shared by every test folder: a headless Debian Chromium driven by Playwright
(the dashboard's pages and the HTML reports are checked in it)."""

from __future__ import annotations

import os
import shutil

import pytest

CHROMIUM = os.environ.get("EKSTRETCH_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync"]


@pytest.fixture(scope="session")
def browser():
    """Headless Debian Chromium through Playwright (skips when either is missing)."""
    if not (os.path.exists(CHROMIUM) or shutil.which(CHROMIUM)):
        if os.environ.get("CI") == "true":  # .ci/run installs it: never skip silently there
            pytest.fail(f"no Chromium at {CHROMIUM} in CI (.ci/run should have installed it)")
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium; CI installs it)")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="Playwright not installed (pip install playwright)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser):
    """A fresh browser context and page (1500×1100 viewport)."""
    # bypass_csp: Playwright's wait_for_function evaluates strings, which the page's own
    # Content-Security-Policy (script-src 'self') rightly forbids
    ctx = browser.new_context(viewport={"width": 1500, "height": 1100}, bypass_csp=True)
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.js_errors = errors  # type: ignore[attr-defined]
    try:
        yield pg
    finally:
        ctx.close()
