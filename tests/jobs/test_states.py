"""The state machine: every (state, event) pair, and the job state derived from frames."""

from __future__ import annotations

import itertools

import pytest
from isomarch.server.jobs.states import (
    EVENTS,
    FrameState,
    FrameStatus,
    IllegalTransition,
    JobState,
    apply,
    job_state,
)

Q, R, D, F, C = (
    FrameState.queued,
    FrameState.running,
    FrameState.done,
    FrameState.failed,
    FrameState.canceled,
)

#: (state, event) -> state after, for a frame with no failures and no cancel asked; a pair
#: missing from the table is illegal. Written from the diagram of states.py's docstring.
LEGAL = {
    (Q, "start"): R,
    (Q, "cancel"): C,
    (R, "finish"): D,
    (R, "fail"): Q,
    (R, "lose"): Q,
    (R, "requeue"): Q,
    (R, "stop"): C,
    (R, "cancel"): R,
    (D, "cancel"): D,
    (F, "cancel"): F,
    (C, "cancel"): C,
    (F, "retry"): Q,
    (C, "retry"): Q,
}


@pytest.mark.parametrize(("state", "event"), list(itertools.product(FrameState, EVENTS)))
def test_every_pair_is_legal_exactly_as_the_diagram_says(state: FrameState, event: str) -> None:
    f = FrameStatus(state=state, attempts=1)
    if (state, event) in LEGAL:
        assert apply(f, event).state is LEGAL[(state, event)]
    else:
        with pytest.raises(IllegalTransition) as info:
            apply(f, event)
        assert info.value.state is state and info.value.event == event


def test_unknown_event_is_illegal() -> None:
    with pytest.raises(IllegalTransition):
        apply(FrameStatus(), "explode")


def test_start_counts_attempts_and_clears_the_last_error() -> None:
    f = FrameStatus(state=Q, attempts=2, failures=1, error="boom")
    g = apply(f, "start")
    assert (g.state, g.attempts, g.failures, g.error) == (R, 3, 1, None)


def test_fail_requeues_until_the_limit_then_fails() -> None:
    f = FrameStatus()
    for k in range(1, 3):
        f = apply(apply(f, "start"), "fail", error=f"err {k}", max_failures=3)
        assert (f.state, f.failures, f.error) == (Q, k, f"err {k}")
    f = apply(apply(f, "start"), "fail", error="err 3", max_failures=3)
    assert (f.state, f.failures, f.attempts, f.error) == (F, 3, 3, "err 3")


def test_lose_counts_as_a_failure_with_its_own_message() -> None:
    f = apply(apply(FrameStatus(), "start"), "lose", max_failures=1)
    assert f.state is F and f.failures == 1 and "lost" in (f.error or "")


def test_fail_without_a_message_still_says_why() -> None:
    assert apply(apply(FrameStatus(), "start"), "fail").error == "failed"


def test_requeue_is_not_a_failure() -> None:
    f = apply(apply(FrameStatus(), "start"), "requeue")
    assert (f.state, f.failures, f.attempts) == (Q, 0, 1)


def test_cancel_of_a_running_frame_only_raises_the_flag() -> None:
    running = apply(FrameStatus(), "start")
    asked = apply(running, "cancel")
    assert asked.state is R and asked.cancel_requested
    # then the worker stops, or finishes (the frame is kept), or fails, or the service restarts
    assert apply(asked, "stop").state is C
    assert apply(asked, "finish").state is D
    failed = apply(asked, "fail", error="x", max_failures=5)
    assert failed.state is C and failed.failures == 1
    assert apply(asked, "lose", max_failures=5).state is C
    assert apply(asked, "requeue").state is C


def test_cancel_of_a_queued_frame_cancels_it_now() -> None:
    f = apply(FrameStatus(), "cancel")
    assert f.state is C and f.cancel_requested


def test_cancel_leaves_finished_frames_as_they_are() -> None:
    for state in (D, F, C):
        f = FrameStatus(state=state, attempts=2, failures=1, error="e")
        assert apply(f, "cancel") == f


def test_retry_resets_failures_cancel_and_error_but_keeps_attempts() -> None:
    f = FrameStatus(state=F, attempts=3, failures=3, cancel_requested=True, error="boom")
    g = apply(f, "retry")
    assert (g.state, g.attempts, g.failures, g.cancel_requested, g.error) == (Q, 3, 0, False, None)


def test_apply_never_modifies_its_argument() -> None:
    f = FrameStatus()
    apply(f, "start")
    assert f == FrameStatus()


@pytest.mark.parametrize(
    ("frames", "cancel", "expected"),
    [
        ([Q, Q], False, JobState.queued),
        ([R, Q], False, JobState.running),
        ([D, Q], False, JobState.running),  # some finished, some wait
        ([F, Q], False, JobState.running),
        ([D, D], False, JobState.done),
        ([D, F], False, JobState.failed),
        ([D, F, C], False, JobState.failed),
        ([D, C], False, JobState.canceled),
        ([R, C], True, JobState.running),  # canceled, but a frame has not stopped yet
        ([D, C], True, JobState.canceled),
        ([D, D], True, JobState.canceled),  # a cancel was asked: the job says so
        ([C, F], True, JobState.canceled),
        ([D], False, JobState.done),
        ([F], False, JobState.failed),
    ],
)
def test_job_state(frames, cancel, expected) -> None:
    assert job_state(frames, cancel) is expected
    assert job_state(iter(frames), cancel) is expected  # any iterable
