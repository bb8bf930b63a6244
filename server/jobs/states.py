"""The one state machine of jobs and frames, shared by the embedded queue and the farm.

Every change of a frame's state goes through :func:`apply`; a job's state is never stored on
its own, it is :func:`job_state` of its frames (and whether a cancel was asked), so the two can
never disagree.

Frame states and the events that move them::

    queued  --start-->  running  --finish-->  done
       |                  |  \\--fail / lose--> queued   (failures < max_failures)
       |                  |   \\-fail / lose--> failed   (the retry limit is spent)
       |                  |----requeue------> queued   (the service restarted: no failure)
       |                  \\----stop---------> canceled (a cancel reached the worker)
       \\---cancel-------> canceled
    failed, canceled --retry--> queued (failures reset)

``cancel`` on a running frame does not change its state: it raises ``cancel_requested``, and
the worker stops at its next cancel poll (``stop``) or finishes the frame (``finish``: the frame
is done and kept). ``lose`` is a worker that vanished mid-frame (a lease that ran out, an
abandoned RQ job): it counts as a failure, like an error. ``attempts`` counts starts.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from enum import StrEnum


class FrameState(StrEnum):
    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    canceled = "canceled"


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    canceled = "canceled"


TERMINAL = frozenset({FrameState.done, FrameState.failed, FrameState.canceled})
#: job states a job does not leave but by a retry
JOB_TERMINAL = frozenset({JobState.done, JobState.failed, JobState.canceled})

#: default number of failed tries before a frame is failed (the service setting overrides it)
MAX_FAILURES = 3


class IllegalTransition(ValueError):
    """An event that does not apply to the frame's state (a stale or duplicate report)."""

    def __init__(self, state: FrameState, event: str) -> None:
        super().__init__(f"event {event!r} does not apply to a {state.value} frame")
        self.state = state
        self.event = event


@dataclass(frozen=True)
class FrameStatus:
    """What the state machine knows of one frame."""

    state: FrameState = FrameState.queued
    attempts: int = 0
    failures: int = 0
    cancel_requested: bool = False
    error: str | None = None


EVENTS = ("start", "finish", "fail", "lose", "requeue", "stop", "cancel", "retry")


def apply(
    f: FrameStatus, event: str, *, error: str | None = None, max_failures: int = MAX_FAILURES
) -> FrameStatus:
    """The frame after ``event``; :class:`IllegalTransition` when it does not apply."""
    s = f.state
    if event == "start" and s is FrameState.queued:
        return replace(f, state=FrameState.running, attempts=f.attempts + 1, error=None)
    if event == "finish" and s is FrameState.running:
        return replace(f, state=FrameState.done, error=None)
    if event in ("fail", "lose") and s is FrameState.running:
        failures = f.failures + 1
        message = error or ("the worker was lost mid-frame" if event == "lose" else "failed")
        if f.cancel_requested:
            return replace(f, state=FrameState.canceled, failures=failures, error=message)
        spent = failures >= max_failures
        return replace(
            f,
            state=FrameState.failed if spent else FrameState.queued,
            failures=failures,
            error=message,
        )
    if event == "requeue" and s is FrameState.running:
        if f.cancel_requested:
            return replace(f, state=FrameState.canceled)
        return replace(f, state=FrameState.queued)
    if event == "stop" and s is FrameState.running:
        return replace(f, state=FrameState.canceled)
    if event == "cancel":
        if s is FrameState.queued:
            return replace(f, state=FrameState.canceled, cancel_requested=True)
        if s is FrameState.running:
            return replace(f, cancel_requested=True)
        return f  # a finished frame stays as it is
    if event == "retry" and s in (FrameState.failed, FrameState.canceled):
        return replace(f, state=FrameState.queued, failures=0, cancel_requested=False, error=None)
    raise IllegalTransition(s, event)


def job_state(frames: Iterable[FrameState], cancel_requested: bool = False) -> JobState:
    """A job's state from its frames' states.

    canceled: a cancel was asked and nothing runs any more; running: a frame runs, or some are
    finished and some still wait; queued: nothing has started; done: every frame is done;
    failed: nothing waits or runs and some frame failed."""
    states = list(frames)
    if any(s is FrameState.running for s in states):
        return JobState.running
    waiting = any(s is FrameState.queued for s in states)
    if cancel_requested and not waiting:
        return JobState.canceled
    if waiting:
        return JobState.running if any(s in TERMINAL for s in states) else JobState.queued
    if all(s is FrameState.done for s in states):
        return JobState.done
    if any(s is FrameState.failed for s in states):
        return JobState.failed
    return JobState.canceled
