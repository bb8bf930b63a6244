"""render/scheduler.py: the one path to the devices, its two lanes and its bounds.

The renderers here are turnstiles: each call waits for a token the test hands out, so the order
in which a device takes work is observed, not timed.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import pytest
from isomarch.server.render.scheduler import QueueFull, RenderTimedOut, Scheduler

from tests.api.helpers import until

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


class Turnstile:
    """A device whose every piece of work waits for a token; it logs what it ran, in order."""

    def __init__(self) -> None:
        self.tokens = threading.Semaphore(0)
        self.log: list[str] = []
        self.entered = threading.Semaphore(0)

    def run(self, name: str) -> str:
        self.entered.release()
        assert self.tokens.acquire(timeout=20), f"{name} never got its token"
        self.log.append(name)
        return name

    def render(self, scene: Any, cancel: Any = None, *, field: Any = None) -> Any:
        raise AssertionError("the scheduler itself never renders")


def batch(s: Scheduler, dev: Turnstile, name: str, priority: int = 0) -> None:
    assert s.submit(name, lambda r, i: dev.run(name), priority)


async def test_an_interactive_render_goes_before_every_queued_job_frame() -> None:
    dev = Turnstile()
    s = Scheduler([dev], queue_size=2, queue_timeout_s=30)
    s.start()
    try:
        for name in ("f0", "f1", "f2"):
            batch(s, dev, name)
        assert dev.entered.acquire(timeout=10)  # f0 is on the device
        render = asyncio.ensure_future(
            s.render(lambda r, cancel: dev.run("interactive"), budget_s=30, grace_s=1)
        )
        await until(lambda: s.waiting == 1)
        for _ in range(4):
            dev.tokens.release()
        result, job = await render
        assert result == "interactive" and job.renderer_index == 0
        await until(lambda: len(dev.log) == 4)
        # it waited for the frame in flight only, then went first
        assert dev.log == ["f0", "interactive", "f1", "f2"]
    finally:
        s.stop()


async def test_job_frames_run_by_priority_then_submission_order() -> None:
    dev = Turnstile()
    s = Scheduler([dev])
    s.start()
    try:
        batch(s, dev, "hold")
        assert dev.entered.acquire(timeout=10)
        batch(s, dev, "low-a", 0)
        batch(s, dev, "high", 5)
        batch(s, dev, "low-b", 0)
        assert not s.submit("high", lambda r, i: None)  # queued already: runs once
        assert s.revoke("low-a") and not s.revoke("low-a")
        for _ in range(3):
            dev.tokens.release()
        await until(lambda: len(dev.log) == 3)
        assert dev.log == ["hold", "high", "low-b"]
    finally:
        s.stop()


async def test_the_budget_starts_when_the_render_starts_not_when_it_was_queued() -> None:
    now = [0.0]
    dev = Turnstile()
    s = Scheduler([dev], queue_timeout_s=30, clock=lambda: now[0])
    s.start()
    seen: list[bool] = []
    try:
        batch(s, dev, "frame")
        assert dev.entered.acquire(timeout=10)

        def work(r: Any, cancel: Any) -> str:
            seen.append(cancel())  # at its start: budget untouched by the wait
            now[0] += 4.0
            seen.append(cancel())  # 4 of 5 s spent
            now[0] += 2.0
            seen.append(cancel())  # 6 of 5 s: the renderer would stop here
            return "done"

        render = asyncio.ensure_future(s.render(work, budget_s=5, grace_s=1))
        await until(lambda: s.waiting == 1)
        now[0] += 100.0  # a long wait in the queue
        dev.tokens.release()
        (result, job) = await render
        assert result == "done" and seen == [False, False, True]
        assert job.queue_s == pytest.approx(100.0)
    finally:
        s.stop()


async def test_a_render_not_started_within_the_queue_timeout_is_refused_and_withdrawn() -> None:
    dev = Turnstile()
    s = Scheduler([dev], queue_timeout_s=0.2)
    s.start()
    try:
        batch(s, dev, "frame")
        assert dev.entered.acquire(timeout=10)
        ran: list[str] = []
        with pytest.raises(QueueFull, match="queue_timeout_s"):
            await s.render(lambda r, c: ran.append("x"), budget_s=5, grace_s=1)
        assert s.waiting == 0
        batch(s, dev, "next")
        dev.tokens.release()
        dev.tokens.release()
        await until(lambda: len(dev.log) == 2)
        assert dev.log == ["frame", "next"] and ran == []
    finally:
        s.stop()


async def test_capacity_counts_interactive_renders_not_job_frames() -> None:
    """Job frames on every device do not fill the queue: an interactive render waits for at
    most one of them. The queue's places are for interactive renders."""
    dev = Turnstile()
    s = Scheduler([dev], queue_size=1, queue_timeout_s=30)
    s.start()
    try:
        batch(s, dev, "frame")
        assert dev.entered.acquire(timeout=10)
        assert s.capacity == 2 and s.batch_running == 1
        first = asyncio.ensure_future(s.render(lambda r, c: dev.run("a"), budget_s=30, grace_s=1))
        second = asyncio.ensure_future(s.render(lambda r, c: dev.run("b"), budget_s=30, grace_s=1))
        await until(lambda: s.waiting == 2)
        with pytest.raises(QueueFull, match="full"):
            s.admit_or_raise()
        assert s.retry_after_s() >= 1
        for _ in range(3):
            dev.tokens.release()
        assert (await first)[0] == "a" and (await second)[0] == "b"
        assert dev.log == ["frame", "a", "b"]
    finally:
        s.stop()


async def test_a_render_past_budget_and_grace_is_answered_and_its_device_comes_back() -> None:
    dev = Turnstile()
    s = Scheduler([dev], queue_timeout_s=30)
    s.start()
    try:
        with pytest.raises(RenderTimedOut) as info:
            await s.render(lambda r, c: dev.run("stuck"), budget_s=0.05, grace_s=0.05)
        assert not info.value.stopped
        dev.tokens.release()  # the runaway kernel returns
        dev.tokens.release()
        result, _ = await s.render(lambda r, c: dev.run("after"), budget_s=30, grace_s=1)
        assert result == "after" and dev.log == ["stuck", "after"]
    finally:
        s.stop()


async def test_a_cancelled_request_leaves_the_queue() -> None:
    dev = Turnstile()
    s = Scheduler([dev], queue_timeout_s=30)
    s.start()
    try:
        batch(s, dev, "frame")
        assert dev.entered.acquire(timeout=10)
        ran: list[str] = []
        render = asyncio.ensure_future(s.render(lambda r, c: ran.append("x"), budget_s=5,
                                                grace_s=1))
        await until(lambda: s.waiting == 1)
        render.cancel()
        with pytest.raises(asyncio.CancelledError):
            await render
        assert s.waiting == 0
        dev.tokens.release()
        await until(lambda: dev.log == ["frame"])
        assert ran == []
    finally:
        s.stop()


def test_run_goes_to_the_device_it_names() -> None:
    a, b = Turnstile(), Turnstile()
    s = Scheduler([a, b])
    s.start()
    try:
        a.tokens.release()
        b.tokens.release()
        got = [s.run(lambda r: r.run(f"on-{'a' if r is a else 'b'}"), device=i) for i in (1, 0)]
        assert got == ["on-b", "on-a"]
    finally:
        s.stop()
