"""The step protocol (docs/design.md §2), without ROS: pairing, step 0, executed reports, timeouts, duplicates."""

from __future__ import annotations

import pytest

from hapfi_ros.errors import InvalidInput
from hapfi_ros.ros_io import Detections
from hapfi_ros.step_assembler import NO_DETECTIONS, NO_NEW_FRAME, StepAssembler

MS = 1_000_000
SLOP = 20 * MS
TIMEOUT = 2000 * MS


def detections(stamp_ns: int) -> Detections:
    return Detections(stamp_ns, "camera", 8, 8, ({"label": "Apple", "score": 1.0, "bbox": [0, 0, 1, 1]},))


def frame(assembler: StepAssembler, stamp_ns: int, detections_first: bool = False):
    """Deliver an image and its detections (image stands for the pixels: its own stamp)."""
    if detections_first:
        return assembler.add_detections(detections(stamp_ns)) + assembler.add_image(stamp_ns, f"img{stamp_ns}", 0)
    return assembler.add_image(stamp_ns, f"img{stamp_ns}", 0) + assembler.add_detections(detections(stamp_ns))


def make(**options) -> StepAssembler:
    return StepAssembler(SLOP, TIMEOUT, **options)


def test_step0_uses_the_first_frame_after_the_instruction_not_an_older_one():
    assembler = make()
    assembler.reset(0)
    frame(assembler, 100 * MS)  # frames of a first episode...
    assembler.request_next(100 * MS, 0)
    assert frame(assembler, 200 * MS)[0].step == 1
    assert assembler.reset(10) == []  # new instruction: the buffered frames belong to the old episode
    assert assembler.poll(10 + TIMEOUT) == []  # nothing of this episode to fall back on
    [ready] = frame(assembler, 150 * MS)  # arrival order counts for step 0, not the stamp
    assert (ready.episode, ready.step, ready.frame.stamp_ns, ready.stale) == (1, 0, 150 * MS, False)


def test_image_and_detections_pair_by_stamp_within_the_slop_in_either_order():
    assembler = make()
    assembler.reset(0)
    assert assembler.add_image(1000 * MS, "a", 0) == []
    assert assembler.add_detections(detections(1000 * MS + SLOP + 1)) == []  # too far apart
    [ready] = assembler.add_detections(detections(1000 * MS + SLOP - 1))
    assert ready.frame.rgb == "a" and ready.frame.detections.stamp_ns == 1000 * MS + SLOP - 1
    assembler.request_next(1500 * MS, 0)
    [ready] = frame(assembler, 1600 * MS, detections_first=True)
    assert ready.frame.stamp_ns == 1600 * MS and ready.frame.detections is not None


def test_executed_waits_for_a_frame_at_or_after_its_stamp_and_newer_than_the_last():
    assembler = make()
    assembler.reset(0)
    frame(assembler, 100 * MS)
    # Frames received while no request is open only refresh the buffer.
    assert frame(assembler, 200 * MS) == [] and frame(assembler, 300 * MS) == []
    [ready] = assembler.request_next(250 * MS, 0)  # already received: the first one at/after the stamp
    assert (ready.step, ready.frame.stamp_ns) == (1, 300 * MS)
    assert assembler.request_next(300 * MS, 0) == []  # 300 is at the stamp but not newer than step 1's
    assert frame(assembler, 290 * MS) == []  # older than the report
    [ready] = frame(assembler, 400 * MS)
    assert (ready.step, ready.frame.stamp_ns, ready.stale) == (2, 400 * MS, False)


def test_each_request_is_answered_once_and_duplicates_are_harmless():
    assembler = make()
    assembler.reset(0)
    answers = []
    for _ in range(3):  # a driver re-publishing the same frame while it waits
        answers += frame(assembler, 100 * MS)
    assert [ready.step for ready in answers] == [0]
    assembler.request_next(200 * MS, 0)
    for _ in range(3):
        answers += frame(assembler, 200 * MS)
    assert [ready.step for ready in answers] == [0, 1]
    assert assembler.duplicates == 4 * 2
    assert assembler.poll(10 * TIMEOUT) == [] and not assembler.waiting


def test_timeout_answers_from_the_newest_frame_and_says_it_is_stale():
    assembler = make()
    assembler.reset(0)
    frame(assembler, 100 * MS)
    assert assembler.request_next(500 * MS, 1000) == []  # the frame after the report is lost
    assert assembler.poll(1000 + TIMEOUT - 1) == []
    [ready] = assembler.poll(1000 + TIMEOUT)
    assert (ready.step, ready.frame.stamp_ns, ready.stale) == (1, 100 * MS, True)
    assert (ready.cause, ready.missing_ns) == (NO_NEW_FRAME, 500 * MS)  # a frame at or after the report
    assert assembler.stale_steps == 1
    assert frame(assembler, 600 * MS) == []  # the late frame does not answer step 1 again


def test_timeout_falls_back_to_an_image_whose_detections_never_came():
    assembler = make()
    assembler.reset(0)
    assembler.add_image(100 * MS, "lonely", 0)
    [ready] = assembler.poll(TIMEOUT)
    assert ready.frame.rgb == "lonely" and ready.frame.detections is None and ready.stale
    assert (ready.cause, ready.missing_ns) == (NO_DETECTIONS, 100 * MS)


def test_a_stale_step_names_the_detections_of_an_image_that_would_have_fitted():
    assembler = make()
    assembler.reset(0)
    frame(assembler, 100 * MS)
    assembler.request_next(500 * MS, 0)
    assembler.add_image(600 * MS, "fits, but alone", 0)
    assembler.add_detections(detections(300 * MS))  # stamped off: pairs with nothing
    [ready] = assembler.poll(TIMEOUT)
    # The newest complete frame answers; what was missing is the detections of the image at 600 ms.
    assert (ready.frame.stamp_ns, ready.cause, ready.missing_ns) == (100 * MS, NO_DETECTIONS, 600 * MS)
    assert (assembler.newest_image_ns, assembler.newest_detections_ns) == (600 * MS, 300 * MS)


def test_without_detections_required_a_frame_waits_sync_slop_for_them_then_goes_alone():
    assembler = make(detections_required=False)
    assembler.reset(0)
    assert assembler.add_image(100 * MS, "a", now_ns=0) == []
    assert assembler.poll(SLOP - 1) == []  # its detections may still come
    [ready] = assembler.poll(SLOP)
    assert (ready.frame.rgb, ready.frame.detections, ready.stale) == ("a", None, False)
    assert assembler.add_detections(detections(100 * MS)) == [] and assembler.late_detections == 1
    assembler.request_next(200 * MS, SLOP)
    [ready] = frame(assembler, 300 * MS)  # detections in time pair as ever
    assert ready.frame.detections is not None and assembler.frames_without_detections == 1
    assembler.request_next(400 * MS, SLOP)
    assembler.add_image(500 * MS, "b", now_ns=SLOP)
    [ready] = assembler.add_image(600 * MS, "c", now_ns=2 * SLOP)  # a newer image sends the waiting one alone
    assert (ready.step, ready.frame.rgb) == (2, "b")


def test_executed_while_a_request_is_open_answers_it_first():
    assembler = make()
    assembler.reset(0)
    frame(assembler, 100 * MS)
    assembler.request_next(500 * MS, 0)
    answers = assembler.request_next(600 * MS, 0)  # a second report before step 1 was answered
    assert [(ready.step, ready.stale) for ready in answers] == [(1, True)]
    [ready] = frame(assembler, 700 * MS)
    assert ready.step == 2


def test_buffers_stay_bounded_and_count_unpaired_drops():
    assembler = make(buffer_size=3)
    assembler.reset(0)
    frame(assembler, 1)
    for stamp in range(10):
        assembler.add_image((stamp + 1) * 100 * MS, "no detections", 0)
    assert len(assembler.frames) <= 3 and assembler.frames_dropped == 7
    for stamp in range(5):
        assembler.add_detections(detections(stamp * 100 * MS + 50 * MS))  # their images were lost
    assert (assembler.detections_dropped, assembler.dropped_detections_ns) == (2, 150 * MS)


def test_image_only_and_language_only_planners():
    image_only = make(needs_detections=False)
    [ready] = image_only.reset(0) + image_only.add_image(5, "x", 0)
    assert ready.frame.detections is None and image_only.add_detections(detections(5)) == []
    language_only = make(needs_image=False)
    [ready] = language_only.reset(0)
    assert ready.frame is None and ready.step == 0
    [ready] = language_only.request_next(None, 0)
    assert ready.step == 1


def test_frame_trigger_picks_the_newest_new_frame():
    assembler = make(pick_newest=True)
    assembler.reset(0)
    frame(assembler, 100 * MS)
    frame(assembler, 200 * MS)
    frame(assembler, 300 * MS)
    [ready] = assembler.request_next(None, 0)
    assert ready.frame.stamp_ns == 300 * MS
    assert assembler.request_next(None, 0) == []


def test_executed_before_any_instruction_is_rejected():
    with pytest.raises(InvalidInput, match="instruction first"):
        make().request_next(0, 0)
    with pytest.raises(InvalidInput):
        StepAssembler(-1, TIMEOUT)


def test_a_named_step_skips_ahead_but_never_back():
    assembler = make(needs_image=False)
    assembler.reset(0)
    [ready] = assembler.request_next(1, 0, step=4)
    assert (ready.step, assembler.step) == (4, 4)
    with pytest.raises(InvalidInput, match="step 4 is already planned"):
        assembler.request_next(2, 0, step=4)
