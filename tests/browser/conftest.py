"""The real service in a subprocess (temp SQLite file, simulator fleet) and a real headless Chromium.

One service and one browser per test module keep the folder fast on a shared 2-core machine;
each test gets its own browser context (cookies are not shared between tests).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dashboard_service import running_service

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """The service on the simulated restaurant. One simulated robot is enough for the dashboard and
    halves the rendering load on shared cores."""
    with running_service(tmp_path_factory.mktemp("service"), ["--sim"], {"TABLESIDE_SIM_ROBOTS": "1"}) as svc:
        yield svc


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        pytest.skip("Debian chromium is not installed (make test installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, service):
    """A fresh browser context (no cookies) on a tablet-sized landscape viewport."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, device_scale_factor=1)
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.js_errors = errors
    yield pg
    ctx.close()
