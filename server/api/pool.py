"""The renderers of the service and the bounded queue in front of them.

One :class:`RenderPool` owns one renderer per configured device. A renderer runs one render at a
time on a dedicated thread; requests beyond the renderers wait in a queue of ``queue_size``
places, and a request that finds the queue full, or waits longer than ``queue_timeout_s``, gets
:class:`QueueFull` (answered 503 with Retry-After).

A render has a time budget. OpenCL kernels cannot be interrupted, so the budget is enforced
through the renderer's ``cancel`` hook, which it polls between kernel launches: once the
deadline has passed the hook says so and the renderer raises its cancellation error. If even
that does not come back within ``grace_s``, the request is answered anyway and the renderer goes
back into the pool only when its thread finally returns, so a runaway kernel costs capacity,
never correctness.

Nothing here knows HTTP; it depends only on the small :class:`RendererLike` protocol.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

T = TypeVar("T")


class FrameLike(Protocol):
    channels: dict[str, Any]
    stats: dict[str, Any]

    def to_exr(self) -> bytes: ...


class RendererLike(Protocol):
    def render(self, scene: Any, cancel: Callable[[], bool] | None = None) -> FrameLike: ...

    def estimate(self, scene: Any) -> dict[str, Any]: ...


class QueueFull(Exception):
    """No device and no queue place within the wait allowed."""

    def __init__(self, retry_after_s: int, reason: str) -> None:
        super().__init__(reason)
        self.retry_after_s = retry_after_s
        self.reason = reason


class RenderTimedOut(Exception):
    """The render ran past its budget and was stopped (or abandoned after the grace)."""

    def __init__(self, budget_s: float, elapsed_s: float, stopped: bool) -> None:
        super().__init__(f"render over its {budget_s:g} s budget after {elapsed_s:.3f} s")
        self.budget_s = budget_s
        self.elapsed_s = elapsed_s
        self.stopped = stopped


@dataclass
class Deadline:
    """The cancel hook handed to a renderer: true once the budget is spent or on request."""

    at: float
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self) -> None:
        self._flag = threading.Event()

    def cancel(self) -> None:
        """Make the next poll true whatever the clock says (the request went away)."""
        self._flag.set()

    def __call__(self) -> bool:
        return self._flag.is_set() or self.clock() >= self.at


@dataclass
class Job:
    """What a render call returns besides its result."""

    renderer_index: int
    queue_s: float
    run_s: float


class RenderPool:
    """Renderers behind a bounded queue; see the module docstring."""

    def __init__(
        self,
        renderers: Sequence[RendererLike],
        *,
        queue_size: int,
        queue_timeout_s: float,
        cancelled: type[BaseException] | tuple[type[BaseException], ...],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not renderers:
            raise ValueError("a render pool needs at least one renderer")
        self.renderers = list(renderers)
        self.queue_size = queue_size
        self.queue_timeout_s = queue_timeout_s
        self.cancelled = cancelled
        self.clock = clock
        self.running = 0
        self.waiting = 0
        self._free: asyncio.Queue[int] | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._mean_run_s = 1.0  # EWMA of render wall time, for Retry-After
        self.on_change: Callable[[RenderPool], None] = lambda pool: None

    @property
    def capacity(self) -> int:
        return len(self.renderers) + self.queue_size

    def admit_or_raise(self) -> None:
        """Raise :class:`QueueFull` now if a render would be refused (load shedding before the
        body is read; :meth:`render` checks again)."""
        if self.running + self.waiting >= self.capacity:
            raise QueueFull(self.retry_after_s(), "the render queue is full")

    # -- life cycle: the asyncio objects belong to the serving loop
    def start(self) -> None:
        self._free = asyncio.Queue()
        for i in range(len(self.renderers)):
            self._free.put_nowait(i)
        self._executor = ThreadPoolExecutor(
            max_workers=len(self.renderers), thread_name_prefix="isomarch-render"
        )

    def stop(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
        self._executor = None
        self._free = None

    def retry_after_s(self) -> int:
        """Seconds until a place is likely to free up (at least 1)."""
        backlog = (self.running + self.waiting) / len(self.renderers)
        return max(1, min(120, math.ceil(self._mean_run_s * max(backlog, 1.0))))

    async def render(
        self, fn: Callable[[RendererLike, Deadline], T], *, budget_s: float, grace_s: float
    ) -> tuple[T, Job]:
        """Run ``fn(renderer, cancel)`` on a free renderer's thread; ``cancel`` turns true once
        ``budget_s`` has passed. Raises :class:`QueueFull` or :class:`RenderTimedOut`."""
        if self._free is None or self._executor is None:
            raise RuntimeError("the render pool is not started")
        free = self._free
        self.admit_or_raise()
        t_queued = self.clock()
        self.waiting += 1
        self.on_change(self)
        try:
            index = await asyncio.wait_for(free.get(), timeout=self.queue_timeout_s)
        except TimeoutError:
            raise QueueFull(
                self.retry_after_s(),
                f"no device came free within queue_timeout_s = {self.queue_timeout_s:g} s",
            ) from None
        finally:
            self.waiting -= 1
        renderer = self.renderers[index]
        self.running += 1
        self.on_change(self)
        t_start = self.clock()
        deadline = Deadline(at=t_start + budget_s, clock=self.clock)
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._executor, fn, renderer, deadline)

        def _release(f: asyncio.Future[T]) -> None:
            # Runs on the loop when the thread returns, which after an abandoned render may be
            # long after the request was answered: only then is the renderer free again.
            run_s = self.clock() - t_start
            self._mean_run_s = 0.8 * self._mean_run_s + 0.2 * run_s
            self.running -= 1
            with contextlib.suppress(asyncio.QueueFull):
                free.put_nowait(index)
            self.on_change(self)
            if not f.cancelled():
                f.exception()  # mark it retrieved: an abandoned render's error is expected

        fut.add_done_callback(_release)
        try:
            # shield: on timeout the thread keeps running (it cannot be stopped mid-kernel);
            # _release puts the renderer back when it returns
            result = await asyncio.wait_for(asyncio.shield(fut), timeout=budget_s + grace_s)
        except TimeoutError:
            deadline.cancel()
            raise RenderTimedOut(budget_s, self.clock() - t_start, stopped=False) from None
        except self.cancelled:
            raise RenderTimedOut(budget_s, self.clock() - t_start, stopped=True) from None
        except asyncio.CancelledError:
            deadline.cancel()  # the request went away: stop the render at the next launch
            raise
        return result, Job(index, t_start - t_queued, self.clock() - t_start)
