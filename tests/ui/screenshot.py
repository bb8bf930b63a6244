"""Make docs/ui-job-page.png: the job page with a finished job's thumbnails, in headless Chromium.

    .venv/bin/python -m tests.ui.screenshot docs/ui-job-page.png

A server of its own (a scratch data directory, no token), three jobs (one canceled, one done,
one running), the done one opened in the page once every thumbnail has loaded. Not a test.
"""

from __future__ import annotations

import argparse
import copy
import math
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from tests.render.helpers import MINIMAL

from . import conftest
from .test_job_page import long_job


def orbit(n: int = 15) -> dict[str, Any]:
    """Five metaballs with noise, the camera going about half around them."""
    scene = copy.deepcopy(MINIMAL)
    scene["mesh"] = {
        "vertices": [
            [-0.55, 0, 0],
            [0.5, 0.1, 0],
            [0, 0.55, 0.1],
            [0.05, -0.5, -0.1],
            [0, 0, 0.45],
        ],
        "radius": 0.62,
        "strength": 1.0,
    }
    scene["camera"].update(width=240, height=180, fov_y_deg=36)
    scene["render"] = {"grid": {"resolution": 48}}
    # the camera on a circle (the frames' own patches: a track moves along a line)
    angles = [math.radians(-80 + 160 * k / (n - 1)) for k in range(n)]
    return {
        "name": "orbit",
        "scene": scene,
        "frames": [
            {
                "camera": {"position": [3.6 * math.sin(a), 1.1, 3.6 * math.cos(a)]},
                "field": {"noise": {"offset": [0, 0, 1.5 * k / (n - 1)]}},
            }
            for k, a in enumerate(angles)
        ],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--running", type=Path, help="also a screenshot of the running job")
    args = ap.parse_args()
    paths = conftest.find_browser()
    with (
        tempfile.TemporaryDirectory() as tmp,
        conftest.serve(Path(tmp)) as base,
        conftest.chromium(paths, size=(1280, 960)) as driver,
        httpx.Client(base_url=base, timeout=60) as c,
    ):

        def until(job_id: str, states: set[str]) -> dict[str, Any]:
            while (j := c.get(f"/v1/jobs/{job_id}").json())["state"] not in states:
                time.sleep(0.1)
            return j

        draft = long_job(40)
        draft["name"] = "noise study"
        first = c.post("/v1/jobs", json=draft).json()["id"]
        while c.get(f"/v1/jobs/{first}").json()["counts"]["done"] < 9:
            time.sleep(0.05)
        c.post(f"/v1/jobs/{first}/cancel")
        until(first, {"canceled"})
        done = c.post("/v1/jobs", json=orbit()).json()["id"]
        until(done, {"done"})
        running = c.post("/v1/jobs", json=long_job(600)).json()["id"]
        driver.get(f"{base}/ui#/jobs/{done}")
        WebDriverWait(driver, 60).until(
            lambda d: (
                d.execute_script(
                    "return [...document.querySelectorAll('#grid .tile img')]"
                    ".filter(i => i.complete && i.naturalWidth > 0).length"
                )
                == 15
            )
        )

        def running_done(d: Any) -> int:  # done frames of the running job, as the list says
            items = d.find_elements(By.CSS_SELECTOR, f'li.job[data-job-id="{running}"]')
            m = re.search(r"(\d+)/600 frames", items[0].text) if items else None
            return int(m.group(1)) if m else 0

        WebDriverWait(driver, 60).until(lambda d: running_done(d) >= 40)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(args.out))
        if args.running:  # the running job too, to look at (not for the docs)
            driver.get(f"{base}/ui#/jobs/{running}")
            WebDriverWait(driver, 30).until(
                lambda d: (
                    d.execute_script("return document.querySelectorAll('#grid .tile img').length")
                    >= 20
                )
            )
            driver.save_screenshot(str(args.running))
        c.post(f"/v1/jobs/{running}/cancel")
        until(running, {"canceled"})
    print(args.out)


if __name__ == "__main__":
    main()
