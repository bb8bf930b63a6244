"""The job page (/ui) and the API docs (/docs) in a real browser, against a real server process.

The server has one PoCL renderer, so its jobs run one after the other by priority: a long job
holds a small one back until it is canceled, which lets a test open the small job in the page
while none of its frames is done and then see its thumbnails arrive without a reload (over the
event stream). Every wait is a WebDriverWait on what the page or the API says, never a sleep.
"""

from __future__ import annotations

import copy
import re
import time
from collections.abc import Callable
from html.parser import HTMLParser
from typing import Any

import httpx
import pytest

from tests.render.helpers import MINIMAL

from .conftest import TOKEN, js_errors

pytestmark = pytest.mark.browser

TERMINAL = {"done", "failed", "canceled"}


def small_job(n: int = 6, priority: int = 0, method: str = "grid") -> dict[str, Any]:
    """n frames at 64x48 on a coarse grid: milliseconds each."""
    scene = copy.deepcopy(MINIMAL)
    scene["camera"].update(width=64, height=48)
    scene["render"] = {"method": method, "grid": {"resolution": 16}}
    return {
        "name": "small turntable",
        "priority": priority,
        "scene": scene,
        "animate": {
            "count": n,
            "tracks": [
                {"path": "/camera/position", "from": [-1.5, 0.3, 3.6], "to": [1.5, 0.3, 3.6]}
            ],
        },
    }


def long_job(n: int = 2000) -> dict[str, Any]:
    """n ray-marched 160x120 frames, about 0.1 s each on PoCL: minutes in all."""
    doc = small_job(n)
    doc["name"] = "long march"
    doc["scene"]["camera"].update(width=160, height=120)
    doc["scene"]["field"]["noise"]["octaves"] = 4
    doc["scene"]["render"] = {"method": "march", "march": {"steps": 512}}
    return doc


def api(base: str, token: str | None = None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=base, headers=headers, timeout=30)


def submit(c: httpx.Client, doc: dict[str, Any]) -> str:
    r = c.post("/v1/jobs", json=doc)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def job_state(c: httpx.Client, job_id: str) -> str:
    return c.get(f"/v1/jobs/{job_id}").json()["state"]


def settle(c: httpx.Client, *job_ids: str) -> None:
    """Cancel what is left of the jobs and wait until they are terminal (the next test starts
    on an idle server)."""
    for jid in job_ids:
        c.post(f"/v1/jobs/{jid}/cancel")
    deadline = time.monotonic() + 60
    while any(job_state(c, jid) not in TERMINAL for jid in job_ids):
        assert time.monotonic() < deadline, "jobs left running"
        time.sleep(0.1)


def loaded_thumbnails(driver: Any) -> int:
    """Thumbnails in the grid that have loaded a picture."""
    return driver.execute_script(
        "return [...document.querySelectorAll('#grid .tile img')]"
        ".filter(i => i.complete && i.naturalWidth > 0).length"
    )


def foreign_resources(driver: Any, base: str) -> list[str]:
    """What the page loaded from anywhere but the service."""
    names = driver.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)"
    )
    return [n for n in names if not n.startswith(base + "/") and not n.startswith("blob:")]


def by_id(driver: Any, element_id: str) -> Any:
    from selenium.webdriver.common.by import By

    return driver.find_element(By.ID, element_id)


def open_job(driver: Any, wait: Callable[..., Any], job_id: str) -> None:
    """Click the job in the list once the list shows it."""
    from selenium.webdriver.common.by import By

    def click(d: Any) -> bool:
        items = d.find_elements(By.CSS_SELECTOR, f'li.job[data-job-id="{job_id}"]')
        if items:
            items[0].click()
        return bool(items)

    wait(click, message=f"job {job_id} never showed in the list")
    wait(lambda d: by_id(d, "job-id").text == job_id, message="the job did not open")


def test_thumbnails_appear_as_the_frames_finish_with_a_token(
    guarded_server: str, driver: Any, wait: Callable[..., Any]
) -> None:
    base = guarded_server
    with api(base, TOKEN) as c:
        hold = submit(c, long_job())  # runs first: the small job waits behind it
        small = submit(c, small_job(6, priority=-10, method="auto"))
        try:
            driver.get(f"{base}/ui")
            # no token yet: the page says it needs one, and lists nothing
            wait(
                lambda d: "needs a token" in by_id(d, "banner").text,
                message="the page did not ask for the token",
            )
            by_id(driver, "token").send_keys(TOKEN)
            by_id(driver, "token-save").click()
            open_job(driver, wait, small)
            assert driver.execute_script("return sessionStorage.getItem('isomarch.token')") == TOKEN
            tiles = driver.execute_script(
                "return [...document.querySelectorAll('#grid .tile')].map(t => t.dataset.state)"
            )
            assert tiles == ["queued"] * 6, tiles
            assert loaded_thumbnails(driver) == 0
            assert job_state(c, small) == "queued"

            assert c.post(f"/v1/jobs/{hold}/cancel").status_code == 202  # let it go
            wait(
                lambda d: loaded_thumbnails(d) == 6,
                timeout=90,
                message="the six thumbnails did not all load",
            )
            assert job_state(c, small) == "done"
            wait(
                lambda d: by_id(d, "job-state").text.lower() == "done",
                message="the page never said the job is done",
            )
            assert by_id(driver, "stat-progress").text == "100%"
            # what the job's 'auto' runs, and why on hover
            method = c.get(f"/v1/jobs/{small}").json()["method_reason"]
            assert by_id(driver, "stat-method").text == "auto: " + method.split(":")[0]
            assert by_id(driver, "stat-method").get_attribute("title") == method
            assert driver.execute_script(
                "return [...document.querySelectorAll('#grid .tile')]"
                ".every(t => t.dataset.state === 'done')"
            )
            size = driver.execute_script(
                "const i = document.querySelector('#grid .tile img');"
                "return [i.naturalWidth, i.naturalHeight]"
            )
            assert size == [64, 48]  # the frame's own size: a thumbnail is never enlarged
            assert by_id(driver, "banner").text == ""
            assert foreign_resources(driver, base) == []
            assert js_errors(driver) == []
        finally:
            settle(c, hold, small)


def test_cancel_and_retry_from_the_page_without_a_token(
    server: str, driver: Any, wait: Callable[..., Any]
) -> None:
    base = server
    with api(base) as c:
        job = submit(c, long_job())
        try:
            driver.get(f"{base}/ui#/jobs/{job}")  # a job's own address opens it
            wait(lambda d: by_id(d, "job-id").text == job, message="the job did not open")
            wait(
                lambda d: by_id(d, "job-state").get_attribute("data-state") == "running",
                message="the page never showed the job running",
            )
            assert not by_id(driver, "banner").is_displayed()  # no token asked for

            by_id(driver, "cancel").click()
            wait(
                lambda d: job_state(c, job) == "canceled",
                timeout=60,
                message="the job was not canceled",
            )
            wait(
                lambda d: by_id(d, "job-state").text.lower() == "canceled",
                message="the page never said canceled",
            )
            wait(lambda d: by_id(d, "retry").is_enabled(), message="retry stayed disabled")
            assert not by_id(driver, "cancel").is_enabled()
            canceled = driver.execute_script(
                "return document.querySelectorAll('#grid .tile[data-state=canceled]').length"
            )
            assert canceled > 0

            by_id(driver, "retry").click()
            wait(
                lambda d: job_state(c, job) in ("queued", "running"),
                message="retry did not queue the job again",
            )
            wait(
                lambda d: (
                    by_id(d, "job-state").get_attribute("data-state") in ("queued", "running")
                ),
                message="the page did not show the retried job",
            )
            wait(lambda d: by_id(d, "cancel").is_enabled(), message="cancel stayed disabled")
            assert foreign_resources(driver, base) == []
            assert js_errors(driver) == []
        finally:
            settle(c, job)


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [v for k, v in attrs if k in ("src", "href") and v]


def test_the_api_docs_load_with_no_cdn(server: str, driver: Any, wait: Callable[..., Any]) -> None:
    from selenium.webdriver.common.by import By

    base = server
    with api(base) as c:
        html = c.get("/docs")
        assert html.status_code == 200
        links = _Links()
        links.feed(html.text)
        assert links.urls and all(re.match(r"^/(?!/)", u) for u in links.urls), links.urls
        assert not re.search(r"https?://", html.text), "the docs page names another host"
        js = next(u for u in links.urls if u.endswith("swagger-ui-bundle.js"))
        r = c.get(js)
        assert r.status_code == 200 and "javascript" in r.headers["content-type"]
        assert len(r.content) > 100_000  # the real bundle, not a stub
        css = next(u for u in links.urls if u.endswith(".css"))
        assert c.get(css).status_code == 200

    driver.get(f"{base}/docs")  # in a browser that can resolve no other host
    wait(
        lambda d: (
            "isomarch"
            in " ".join(
                e.text for e in d.find_elements(By.CSS_SELECTOR, ".swagger-ui .info .title")
            )
        ),
        message="Swagger UI did not render the document",
    )
    paths = wait(
        lambda d: (
            [
                e.text.replace("\u200b", "")
                for e in d.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")
            ]
            or None
        )
    )
    assert "/v1/jobs" in paths and "/v1/render" in paths, paths
    assert foreign_resources(driver, base) == []
    assert js_errors(driver) == []
