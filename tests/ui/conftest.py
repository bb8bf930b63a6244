"""Fixtures of the browser tests: a real ``isomarch-server serve`` process, and headless Chromium
driven by Selenium through Debian's chromedriver.

Without Chromium, its driver or the selenium package the browser tests are skipped, saying
which is missing; under CI (the environment variable CI set, as .ci/run does) that is a
failure instead, so that a green CI run always ran them (the farm tests' rule).

The browser resolves no host name but the loopback address (``--host-resolver-rules``): a page
that loaded anything from a CDN would miss it, so every test here also shows that the page
needs no network.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.api.helpers import free_port, wait_until_serving

SERVER = Path(sys.executable).with_name("isomarch-server")

BROWSER_MARKER = (
    "browser: drives the job page in headless Chromium (Debian's chromium and "
    "chromium-driver, PyPI selenium); skipped, with the reason printed, without them (under "
    "CI=true a missing one fails them)"
)

#: the token of the guarded server
TOKEN = "ui-test-token-0123456789"


def pytest_configure(config: pytest.Config) -> None:
    # pyproject's [tool.pytest.ini_options] markers is where the marker belongs; registered
    # here too while it is not there, so that --strict-markers accepts it either way
    if not any(line.split(":")[0].strip() == "browser" for line in config.getini("markers")):
        config.addinivalue_line("markers", BROWSER_MARKER)


def in_ci() -> bool:
    """True where CI is set (CI=true); CI=0 / CI=false count as unset."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def find_browser() -> tuple[str, str]:
    """(chromium, chromedriver) paths, or a skip (a failure under CI) naming what is missing."""
    chromium = next(
        (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p),
        None,
    )
    driver = shutil.which("chromedriver")
    missing = [
        what
        for what, found in (
            ("chromium (Debian package chromium)", chromium),
            ("chromedriver (Debian package chromium-driver)", driver),
        )
        if found is None
    ]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("the selenium package (pip install selenium; the dev extra)")
    if missing:
        why = f"{' and '.join(missing)} not installed: browser tests skipped"
        if in_ci():
            pytest.fail(
                f"{why.removesuffix(': browser tests skipped')}, and CI is set: a "
                "green CI run must include the browser tests",
                pytrace=False,
            )
        pytest.skip(why)
    assert chromium is not None and driver is not None
    return chromium, driver


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env.update(extra)
    return env


@contextlib.contextmanager
def serve(data: Path, **env: str) -> Iterator[str]:
    """``isomarch-server serve`` on a free loopback port, one PoCL renderer; its base URL."""
    port = free_port()
    log = data / "server.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [
                str(SERVER),
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--log-level",
                "warning",
            ],
            env=_env(
                ISOMARCH_DATA_DIR=str(data / "data"),
                ISOMARCH_WARMUP="false",
                ISOMARCH_DEVICES="pocl",
                **env,
            ),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until_serving(proc, base, log.read_text)
        yield base
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def browser_paths() -> tuple[str, str]:
    return find_browser()


@pytest.fixture(scope="module")
def server(browser_paths: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A service without a token."""
    with serve(tmp_path_factory.mktemp("ui-open")) as base:
        yield base


@pytest.fixture(scope="module")
def guarded_server(browser_paths: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A service with a token (TOKEN)."""
    with serve(tmp_path_factory.mktemp("ui-guarded"), ISOMARCH_TOKEN=TOKEN) as base:
        yield base


@contextlib.contextmanager
def chromium(paths: tuple[str, str], size: tuple[int, int] = (1280, 860)) -> Iterator[Any]:
    """Headless Chromium driven by Selenium, a fresh profile (sessionStorage starts empty)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, chromedriver = paths
    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for arg in (
        "--headless=new",
        "--no-sandbox",  # CI runs as root
        "--disable-dev-shm-usage",
        f"--window-size={size[0]},{size[1]}",
        "--force-device-scale-factor=1",
        "--no-first-run",
        "--disable-extensions",
        "--disable-background-networking",
        "--disable-component-update",
        # nothing but loopback resolves: a page that needs a CDN fails here
        "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1",
    ):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # for js_errors
    d = webdriver.Chrome(service=Service(executable_path=chromedriver), options=opts)
    d.set_page_load_timeout(60)
    try:
        yield d
    finally:
        d.quit()


@pytest.fixture
def driver(browser_paths: tuple[str, str]) -> Iterator[Any]:
    """A browser of its own for each test."""
    with chromium(browser_paths) as d:
        yield d


@pytest.fixture
def wait(driver: Any) -> Callable[..., Any]:
    """``wait(condition, timeout=60, message=...)``: WebDriverWait on the test's driver."""
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.support.ui import WebDriverWait

    def _wait(cond: Callable[[Any], Any], timeout: float = 60, message: str = "") -> Any:
        # an element the page replaced between a find and its use is looked for again
        return WebDriverWait(
            driver,
            timeout,
            poll_frequency=0.1,
            ignored_exceptions=[StaleElementReferenceException],
        ).until(cond, message)

    return _wait


def js_errors(driver: Any) -> list[str]:
    """The page's uncaught exceptions and console.error lines since the last call (a refused
    or failed request is the network's line, not counted: the guarded page gets 401s)."""
    return [
        e["message"]
        for e in driver.get_log("browser")
        if e["level"] == "SEVERE" and e.get("source") in ("javascript", "console-api")
    ]
