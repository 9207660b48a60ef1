"""Debian's chromium, headless, driven by playwright: the real browser for the page tests.

Playwright's own browser downloads are not used (and not available): it launches the
system chromium by path, with a fresh profile and the background services off, so the
browser talks to nothing but the page under test on 127.0.0.1.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions"]


@contextmanager
def chromium_page(width: int = 1600, height: int = 1000, *,
                  ignore_https_errors: bool = False) -> Iterator[object]:
    """A playwright page in headless chromium; everything is closed on exit.
    `ignore_https_errors` for pages served with a certificate of a test's own CA."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="shopfloor-chromium-")
    try:
        with sync_playwright() as pw:
            context = pw.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, headless=True, args=FLAGS,
                viewport={"width": width, "height": height},
                ignore_https_errors=ignore_https_errors)
            try:
                yield context.pages[0] if context.pages else context.new_page()
            finally:
                context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
