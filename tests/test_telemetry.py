"""Telemetry accounting: the buffered path equals the immediate one, exactly."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from gridtick._record import _telemetry as telemetry_module
from gridtick._record._telemetry import TaskTelemetry

PIECE = telemetry_module._PIECE

P = 1_000_000

runs = st.lists(
    st.tuples(
        st.integers(0, 3 * P),  # wake delay after the slot
        st.integers(0, 2 * P),  # execution time
        st.integers(0, 3),  # skipped slots reported
        st.booleans(),  # faulted
    ),
    min_size=1,
    max_size=200,
)


@settings(max_examples=200, deadline=None)
@given(runs, st.integers(1, 300), st.integers(1, 9))
def test_push_and_fold_equal_immediate_records(
    sequence: list[tuple[int, int, int, bool]], fold_every: int, step_every: int
) -> None:
    """Ordinary runs pushed and folded later, in background steps or all at once, give the
    same stats, and the same ``Cycle`` to a run about to start, as recording each at once."""
    telemetry_module._PIECE = 8  # small pieces, so background steps fill histograms
    try:
        _push_and_fold(sequence, fold_every, step_every)
    finally:
        telemetry_module._PIECE = PIECE


def _push_and_fold(
    sequence: list[tuple[int, int, int, bool]], fold_every: int, step_every: int
) -> None:
    immediate = TaskTelemetry("t", P)
    buffered = TaskTelemetry("t", P)
    slot = 0
    for k, (delay, exec_ns, skipped, faulted) in enumerate(sequence):
        slot += 1 + (skipped if k else 0)
        start = slot * P + delay
        end = start + exec_ns
        late_by = delay % P
        # what a run taking a Cycle would be given: the same with runs still buffered
        assert buffered.peek(start, skipped, late_by, 0) == immediate.peek(
            start, skipped, late_by, 0
        )
        immediate.record(start, end, skipped, late_by, 0, faulted, False)
        ordinary = not skipped and not faulted and exec_ns <= P and buffered.anchored
        if ordinary:
            buffered.push(start, end)
        else:
            buffered.record(start, end, skipped, late_by, 0, faulted, False)
        if k % fold_every == 0:
            buffered.fold()
        elif k % step_every == 0:
            buffered.fold_piece()  # the scheduler's background step: one piece
    assert buffered.stats() == immediate.stats()
    assert buffered.slot == immediate.slot
    assert buffered.take_window(0, 1) == immediate.take_window(0, 1)


def test_first_record_anchors_on_late_by() -> None:
    """The first run anchors the grid at start - late_by; later runs count slots."""
    t = TaskTelemetry("t", P)
    first = t.record(5 * P + 300, 5 * P + 400, 0, 300, 0, False, True)
    assert first is not None and (first.slot, first.lateness_ns, first.jitter_ns) == (0, 300, None)
    t.push(6 * P + 50, 6 * P + 60)
    second = t.record(8 * P + 10, 8 * P + 20, 1, 10, 0, False, True)
    assert second is not None
    assert (second.index, second.slot, second.lateness_ns) == (2, 3, 10)
    assert second.jitter_ns == abs((8 * P + 10) - (6 * P + 50) - 2 * P)
    assert t.stats().cycles == 3
