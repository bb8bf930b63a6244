"""The only path to the devices: one thread per renderer, an interactive lane and a batch lane.

Every render of the service goes through one :class:`Scheduler`: POST /v1/render through
:meth:`Scheduler.render` (the interactive lane, FIFO), the embedded job backend's frames through
:meth:`Scheduler.submit` (the batch lane: highest priority first, then submission order,
revocable by key). A device thread that comes free takes the oldest interactive render first
and a job frame only when none waits, so an interactive render waits at most for the frame in
flight on the first device to come free, never for a job's backlog.

Interactive renders are bounded the way a render queue is: ``queue_size`` places beyond the
devices (:attr:`Scheduler.capacity`, counted over interactive renders only, since a job frame
delays one by at most its own time), and a render not started within ``queue_timeout_s`` of
being queued is refused with :class:`QueueFull` (503 with Retry-After). The time budget of a
render starts when its device starts it, not when it was queued. OpenCL kernels cannot be
interrupted, so the budget is enforced through the renderer's ``cancel`` hook (a
:class:`Deadline`), polled between kernel launches; a render that does not come back within
``grace_s`` of its budget is answered :class:`RenderTimedOut` anyway, and its device takes the
next work only once the kernel returns: a runaway kernel costs capacity, never correctness.

Nothing here knows HTTP or jobs, and nothing imports OpenCL: renderers are anything with
``render(scene, cancel)``, and the renderer's cancellation error is passed in
(``cancelled``).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import heapq
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

log = logging.getLogger("isomarch.scheduler")

T = TypeVar("T")


class FrameLike(Protocol):
    """What a render returns: engine.py's Frame, or a test's stand-in."""

    @property
    def channels(self) -> Mapping[str, Any]: ...

    @property
    def stats(self) -> Mapping[str, Any]: ...

    def to_exr(self, *, job: str | None = None, frame: int | None = None) -> bytes: ...


class RendererLike(Protocol):
    """What the scheduler, the job backends and the routes need of a renderer: engine.py's
    Renderer, or a test's stand-in. ``field``: a host-prepared field to reuse (the routes pass
    their estimate's; job workers pass none)."""

    def render(
        self, scene: Any, cancel: Callable[[], bool] | None = None, *, field: Any = None
    ) -> FrameLike: ...


class RenderCancelled(Exception):
    """Raised by a renderer between kernel launches once its cancel hook returned True."""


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
    """What an interactive render returns besides its result."""

    renderer_index: int
    queue_s: float
    run_s: float


@dataclass(eq=False)
class _Interactive(Generic[T]):
    fn: Callable[[RendererLike, Deadline], T]
    budget_s: float
    device: int | None  # None: any device
    queued_at: float
    started: concurrent.futures.Future[tuple[int, float]] = field(
        default_factory=concurrent.futures.Future
    )
    done: concurrent.futures.Future[T] = field(default_factory=concurrent.futures.Future)
    deadline: Deadline | None = None


@dataclass(eq=False)
class _Batch:
    key: str
    fn: Callable[[RendererLike, int], None]


def _awaitable(fut: concurrent.futures.Future[T]) -> asyncio.Future[T]:
    """``fut`` on the running loop; its error counts as retrieved even if no one awaits it (a
    request that timed out or went away no longer does)."""
    wrapped = asyncio.wrap_future(fut)
    wrapped.add_done_callback(lambda f: f.cancelled() or f.exception())
    return wrapped


class Scheduler:
    """The devices' threads and their two lanes; see the module docstring."""

    def __init__(
        self,
        renderers: Sequence[RendererLike],
        *,
        queue_size: int = 4,
        queue_timeout_s: float = 30.0,
        cancelled: type[BaseException] | tuple[type[BaseException], ...] = (),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not renderers:
            raise ValueError("a scheduler needs at least one renderer")
        self.renderers = list(renderers)
        self.queue_size = queue_size
        self.queue_timeout_s = queue_timeout_s
        self.cancelled = cancelled
        self.clock = clock
        #: interactive renders on a device, and queued for one
        self.running = 0
        self.waiting = 0
        #: job frames on a device
        self.batch_running = 0
        self.on_change: Callable[[Scheduler], None] = lambda s: None
        self._cond = threading.Condition()
        self._interactive: collections.deque[_Interactive[Any]] = collections.deque()
        self._heap: list[tuple[int, int, _Batch]] = []
        self._order = itertools.count()
        self._queued: dict[str, _Batch] = {}  # batch keys in the heap, not revoked
        self._busy: set[str] = set()  # batch keys on a device
        self._stop: threading.Event | None = None
        self._threads: list[threading.Thread] = []
        # EWMAs of a render's wall time, for Retry-After
        self._mean_run_s = 1.0
        self._mean_batch_s = 1.0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Starts one thread per renderer. A stopped scheduler may be started again (an app's
        second lifespan); a thread of the last start still in a kernel exits when it returns."""
        if self._stop is not None:
            return
        stop = threading.Event()
        self._stop = stop
        self._threads = [
            threading.Thread(
                target=self._device_loop,
                args=(i, stop),
                name=f"isomarch-device-{i}",
                daemon=True,
            )
            for i in range(len(self.renderers))
        ]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Stops taking work: queued interactive renders are refused, queued job frames are
        dropped (their backend requeues them at its next start); what is on a device finishes
        on its own (a kernel cannot be stopped), without waiting for it here."""
        if self._stop is None:
            return
        with self._cond:
            self._stop.set()
            self._stop = None
            queued = list(self._interactive)
            self._interactive.clear()
            self.waiting = 0
            self._heap.clear()
            self._queued.clear()
            self._cond.notify_all()
        for item in queued:
            if not item.started.done():
                item.started.set_exception(QueueFull(1, "the service is stopping"))
        self._threads = []
        self.on_change(self)

    # ------------------------------------------------------------------ the interactive lane
    @property
    def capacity(self) -> int:
        """Interactive renders admitted at once: one per device and ``queue_size`` waiting."""
        return len(self.renderers) + self.queue_size

    def admit_or_raise(self) -> None:
        """Raise :class:`QueueFull` now if a render would be refused (load shedding before the
        body is read; :meth:`render` checks again)."""
        if self.running + self.waiting >= self.capacity:
            raise QueueFull(self.retry_after_s(), "the render queue is full")

    def retry_after_s(self) -> int:
        """Seconds until a place is likely to free up (at least 1): the interactive backlog per
        device, and a job frame's time when every device is on one."""
        n = len(self.renderers)
        backlog = (self.running + self.waiting) / n
        s = self._mean_run_s * max(backlog, 1.0)
        if self.batch_running >= n:
            s += self._mean_batch_s
        return max(1, min(120, math.ceil(s)))

    async def render(
        self,
        fn: Callable[[RendererLike, Deadline], T],
        *,
        budget_s: float,
        grace_s: float,
        device: int | None = None,
    ) -> tuple[T, Job]:
        """Run ``fn(renderer, cancel)`` on the first device to come free (or on ``device``),
        before any queued job frame; ``cancel`` turns true ``budget_s`` after it starts.
        Raises :class:`QueueFull` or :class:`RenderTimedOut`."""
        if self._stop is None:
            raise RuntimeError("the scheduler is not started")
        self.admit_or_raise()
        item: _Interactive[T] = _Interactive(fn, budget_s, device, self.clock())
        with self._cond:
            self._interactive.append(item)
            self.waiting += 1
            self._cond.notify_all()
        self.on_change(self)
        try:
            index, t_start = await asyncio.wait_for(
                asyncio.shield(_awaitable(item.started)), timeout=self.queue_timeout_s
            )
        except TimeoutError:
            if self._withdraw(item):
                raise QueueFull(
                    self.retry_after_s(),
                    f"no device came free within queue_timeout_s = {self.queue_timeout_s:g} s",
                ) from None
            # a device took it as the wait ran out
            index, t_start = await asyncio.wrap_future(item.started)
        except asyncio.CancelledError:
            if not self._withdraw(item) and item.deadline is not None:
                item.deadline.cancel()  # the request went away: stop at the next launch
            raise
        try:
            # shield: on timeout the thread keeps running (it cannot be stopped mid-kernel)
            result = await asyncio.wait_for(
                asyncio.shield(_awaitable(item.done)), timeout=budget_s + grace_s
            )
        except TimeoutError:
            assert item.deadline is not None
            item.deadline.cancel()
            raise RenderTimedOut(budget_s, self.clock() - t_start, stopped=False) from None
        except self.cancelled:
            raise RenderTimedOut(budget_s, self.clock() - t_start, stopped=True) from None
        except asyncio.CancelledError:
            assert item.deadline is not None
            item.deadline.cancel()
            raise
        return result, Job(index, t_start - item.queued_at, self.clock() - t_start)

    def _withdraw(self, item: _Interactive[Any]) -> bool:
        """Takes a render out of the queue if no device has started it (True if so)."""
        with self._cond:
            try:
                self._interactive.remove(item)
            except ValueError:
                return False
            self.waiting -= 1
        self.on_change(self)
        return True

    # ------------------------------------------------------------------ the batch lane
    def submit(self, key: str, fn: Callable[[RendererLike, int], None], priority: int = 0) -> bool:
        """Queues ``fn(renderer, device_index)`` in the batch lane (highest ``priority`` first,
        then submission order). False (and nothing queued) when ``key`` is queued or running."""
        with self._cond:
            if key in self._queued or key in self._busy:
                return False
            item = _Batch(key, fn)
            heapq.heappush(self._heap, (-priority, next(self._order), item))
            self._queued[key] = item
            self._cond.notify()
        return True

    def revoke(self, key: str) -> bool:
        """Drops a queued batch item (True); False when it is running or unknown."""
        with self._cond:
            return self._queued.pop(key, None) is not None

    def drop(self, keys: Callable[[str], bool]) -> int:
        """Drops every queued batch item whose key ``keys`` accepts; how many."""
        with self._cond:
            gone = [k for k in self._queued if keys(k)]
            for k in gone:
                del self._queued[k]
            return len(gone)

    @property
    def batch_waiting(self) -> int:
        with self._cond:
            return len(self._queued)

    def batch_busy(self, keys: Callable[[str], bool]) -> int:
        """Batch items on a device whose key ``keys`` accepts."""
        with self._cond:
            return sum(1 for k in self._busy if keys(k))

    def wait_batch_done(self, keys: Callable[[str], bool], timeout: float) -> bool:
        """Waits until no batch item whose key ``keys`` accepts is on a device (True), or
        ``timeout`` s have passed (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: not any(keys(k) for k in self._busy), timeout)

    # ------------------------------------------------------------------ the devices' threads
    def _take(self, index: int, stop: threading.Event) -> _Interactive[Any] | _Batch | None:
        with self._cond:
            while not stop.is_set():
                for item in self._interactive:
                    if item.device is None or item.device == index:
                        self._interactive.remove(item)
                        self.waiting -= 1
                        self.running += 1
                        return item
                while self._heap:
                    _, _, batch = heapq.heappop(self._heap)
                    if self._queued.get(batch.key) is batch:
                        del self._queued[batch.key]
                        self._busy.add(batch.key)
                        self.batch_running += 1
                        return batch
                self._cond.wait()
            return None

    def _device_loop(self, index: int, stop: threading.Event) -> None:
        renderer = self.renderers[index]
        while True:
            item = self._take(index, stop)
            if item is None:
                return
            self.on_change(self)
            if isinstance(item, _Interactive):
                self._run_interactive(item, renderer, index)
                continue
            t0 = self.clock()
            try:
                item.fn(renderer, index)
            except Exception:
                log.exception("batch item %s failed outside its own handling", item.key)
            finally:
                with self._cond:
                    self._busy.discard(item.key)
                    self.batch_running -= 1
                    self._mean_batch_s = 0.8 * self._mean_batch_s + 0.2 * (self.clock() - t0)
                    self._cond.notify_all()
                self.on_change(self)

    def _run_interactive(self, item: _Interactive[Any], renderer: RendererLike, index: int) -> None:
        t0 = self.clock()
        item.deadline = Deadline(at=t0 + item.budget_s, clock=self.clock)
        outcome: BaseException | None = None
        result: Any = None
        if item.started.set_running_or_notify_cancel():
            item.started.set_result((index, t0))
            try:
                result = item.fn(renderer, item.deadline)
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting request
                outcome = exc
        # the device is free before the request hears back: whoever the answer wakes sees
        # the scheduler's counts without this render
        with self._cond:
            self.running -= 1
            self._mean_run_s = 0.8 * self._mean_run_s + 0.2 * (self.clock() - t0)
            self._cond.notify_all()
        self.on_change(self)
        if item.done.done():
            return
        if outcome is not None:
            item.done.set_exception(outcome)
        else:
            item.done.set_result(result)

    # ------------------------------------------------------------------ synchronous use
    def run(self, fn: Callable[[RendererLike], T], device: int) -> T:
        """Runs ``fn(renderer)`` on device ``device`` ahead of job frames, from a thread that is
        not the event loop (the warm-up at start-up); waits as long as it takes."""
        item: _Interactive[T] = _Interactive(
            lambda r, _cancel: fn(r), math.inf, device, self.clock()
        )
        with self._cond:
            self._interactive.append(item)
            self.waiting += 1
            self._cond.notify_all()
        return item.done.result()
