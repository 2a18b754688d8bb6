"""The planner's step protocol (docs/design.md §2) as a plain object: which frame answers which request.

A frame is an image paired with the detections of the same stamp (within ``sync_slop_ns``). The
assembler keeps a few recent frames and at most one open request:

- :meth:`StepAssembler.reset` (a new instruction) empties everything and opens step 0, answered by the
  first frame that arrives afterwards (never one of the previous episode);
- :meth:`StepAssembler.request_next` (an executed report with its stamp) opens step n, answered by the
  first frame stamped at or after the report and newer than the frame used for step n-1, already in
  the buffer or still to come; without a stamp (``trigger: frame``) by the newest frame newer than
  the last one used;
- :meth:`StepAssembler.poll` answers an open request from the newest frame it has once
  ``frame_timeout_ns`` has passed (stale, with the :attr:`StepReady.cause`).

With ``detections_required`` false, an image whose detections have not come ``sync_slop_ns`` after it
arrived is a frame without detections (a camera without a detector); detections that come later still
are counted (``late_detections``). Each request is answered exactly once (a :class:`StepReady`).
Duplicated frames (a driver re-publishing while it waits) and lost frames are harmless; frames arriving
while no request is open only refresh the bounded buffer. An image stamped older than the newest image
received since the instruction is out of order: counted (``out_of_order``), never used (late detections
only pair with images still waiting for them). An executed report stamped at or before the previous
report of the episode is a duplicate (or out of order) and is rejected, so one report never advances
the episode twice. Times are passed in (``now_ns``, a monotonic clock) so the object is deterministic;
it is not thread-safe (the planning session calls it from the node's one thread).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

from hapfi_ros.errors import InvalidInput
from hapfi_ros.ros_io import Detections


@dataclass(frozen=True)
class Frame:
    """An image and, when paired, its detections; ``rgb`` is (H, W, 3) uint8."""

    stamp_ns: int
    rgb: Any
    detections: Detections | None = None


#: Why a step was answered from a frame that does not fit it (:attr:`StepReady.cause`).
NO_DETECTIONS = "no detections within sync_slop_s"
NO_NEW_FRAME = "no new frame at or after the report"


@dataclass(frozen=True)
class StepReady:
    """A request answered: plan ``step`` of episode number ``episode`` from ``frame``; ``cause`` says why the
    frame is stale (empty: it fits), and ``missing_ns`` the stamp it concerns: for :data:`NO_DETECTIONS` the
    image that waited for them, for :data:`NO_NEW_FRAME` the report the frame had to be at or after."""

    episode: int
    step: int
    frame: Frame | None
    cause: str = ""
    missing_ns: int | None = None

    @property
    def stale(self) -> bool:
        """Whether the frame was the newest at the timeout rather than one that fits the step."""
        return bool(self.cause)


@dataclass
class _Request:
    step: int
    #: The frame must be stamped at or after this (the executed report's stamp), when given.
    at_or_after_ns: int | None
    #: The frame must be newer than this (the frame used for the previous step), when given.
    newer_than_ns: int | None
    opened_ns: int


class StepAssembler:
    """Pairs images with detections and answers each step request exactly once (module docstring)."""

    def __init__(self, sync_slop_ns: int, frame_timeout_ns: int, needs_image: bool = True,
                 needs_detections: bool = True, pick_newest: bool = False, buffer_size: int = 4,
                 detections_required: bool = True) -> None:
        if sync_slop_ns < 0 or frame_timeout_ns <= 0 or buffer_size < 1:
            raise InvalidInput("sync_slop_s must be >= 0, frame_timeout_s > 0 and the buffer at least 1 frame")
        self.sync_slop_ns = sync_slop_ns
        self.frame_timeout_ns = frame_timeout_ns
        self.needs_image = needs_image
        self.needs_detections = needs_detections and needs_image
        self.pick_newest = pick_newest
        self.detections_required = detections_required
        self.frames: deque[Frame] = deque(maxlen=buffer_size)
        #: Images waiting for their detections: (stamp, rgb, arrival time), in arrival (and stamp) order.
        self._images: deque[tuple[int, Any, int]] = deque(maxlen=buffer_size)
        self._detections: deque[Detections] = deque(maxlen=buffer_size)
        self.episode = -1
        self.step = -1
        self._request: _Request | None = None
        self._last_used_ns: int | None = None
        self.frames_received = 0
        self.frames_dropped = 0
        self.detections_dropped = 0
        self.frames_without_detections = 0
        self.late_detections = 0
        self.duplicates = 0
        self.stale_steps = 0
        self.superseded = 0
        self.out_of_order = 0
        #: Stamps of this episode's newest image (in order) and newest detections, and of the last
        #: detections dropped without an image: what a warning compares.
        self.newest_image_ns: int | None = None
        self.newest_detections_ns: int | None = None
        self.dropped_detections_ns: int | None = None
        self.last_report_ns: int | None = None

    @property
    def waiting(self) -> bool:
        """Whether a request is open."""
        return self._request is not None

    def overdue_ns(self, now_ns: int) -> int:
        """How long the open request has waited past ``frame_timeout_ns`` (0: none open, or still in time)."""
        if self._request is None:
            return 0
        return max(0, now_ns - self._request.opened_ns - self.frame_timeout_ns)

    def reset(self, now_ns: int) -> list[StepReady]:
        """A new instruction: forget every frame, start a new episode and ask for step 0."""
        self.frames.clear()
        self._images.clear()
        self._detections.clear()
        self.episode += 1
        self.step = 0
        self._last_used_ns = None
        self.newest_image_ns = self.newest_detections_ns = self.dropped_detections_ns = self.last_report_ns = None
        self._request = _Request(0, None, None, now_ns)
        return self._answer_from_buffer()

    def request_next(self, at_or_after_ns: int | None, now_ns: int, step: int | None = None) -> list[StepReady]:
        """The previous sub-goal is done (at ``at_or_after_ns`` when known): ask for the next step, or for
        ``step`` when given (later than the current one: reports were lost).

        A request still open is answered first from the newest frame (stale), or dropped and
        counted in ``superseded`` when there is none, so that no step is answered twice.
        """
        if self.episode < 0:
            raise InvalidInput("executed report before any instruction; publish the instruction first")
        if step is not None and step <= self.step:
            raise InvalidInput(f"step {step} asked for, but step {self.step} is already planned or open")
        if at_or_after_ns is not None:
            if self.last_report_ns is not None and at_or_after_ns <= self.last_report_ns:
                raise InvalidInput(f"executed report stamped {at_or_after_ns} ns is not newer than the previous "
                                   f"report ({self.last_report_ns} ns): a duplicate or out of order, ignored")
            self.last_report_ns = at_or_after_ns
        answered: list[StepReady] = []
        if self._request is not None:
            fallback = self._newest()
            if fallback is None:
                self.superseded += 1
                self._request = None
            else:
                answered.append(self._stale(fallback))
        self.step = self.step + 1 if step is None else step
        self._request = _Request(self.step, at_or_after_ns, self._last_used_ns, now_ns)
        return answered + self._answer_from_buffer()

    def add_image(self, stamp_ns: int, rgb: Any, now_ns: int) -> list[StepReady]:
        """An image arrived (at ``now_ns``); pair it with its detections (or wait for them) and answer if it fits."""
        self.frames_received += 1
        if any(frame.stamp_ns == stamp_ns for frame in self.frames) or any(
                item[0] == stamp_ns for item in self._images):
            self.duplicates += 1
            return []
        if self.newest_image_ns is not None and stamp_ns < self.newest_image_ns:
            self.out_of_order += 1
            return []
        self.newest_image_ns = stamp_ns
        if not self.needs_detections:
            return self._add_frame(Frame(stamp_ns, rgb))
        detections = self._take_close(self._detections, stamp_ns, lambda item: item.stamp_ns)
        if detections is not None:
            return self._add_frame(Frame(stamp_ns, rgb, detections))
        if self._keep(self._images, (stamp_ns, rgb, now_ns)) is not None:
            self.frames_dropped += 1
        return self._frames_alone(now_ns)

    def add_detections(self, detections: Detections) -> list[StepReady]:
        """A detections message arrived; pair it with its image (or wait for it)."""
        if not self.needs_detections:
            return []
        stamp_ns = detections.stamp_ns
        self.newest_detections_ns = max(stamp_ns, self.newest_detections_ns or stamp_ns)
        planned_alone = [frame for frame in self.frames if abs(frame.stamp_ns - stamp_ns) <= self.sync_slop_ns]
        if planned_alone and all(frame.detections is None for frame in planned_alone):
            self.late_detections += 1
            return []
        if planned_alone or any(item.stamp_ns == stamp_ns for item in self._detections):
            self.duplicates += 1
            return []
        image = self._take_close(self._images, stamp_ns, lambda item: item[0])
        if image is None:
            dropped = self._keep(self._detections, detections)
            if dropped is not None:
                self.detections_dropped += 1
                self.dropped_detections_ns = dropped.stamp_ns
            return []
        return self._add_frame(Frame(image[0], image[1], detections))

    def poll(self, now_ns: int) -> list[StepReady]:
        """Answer the open request from the newest frame once it has waited ``frame_timeout_ns``."""
        answered = self._frames_alone(now_ns)
        request = self._request
        if answered or request is None or now_ns - request.opened_ns < self.frame_timeout_ns:
            return answered
        fallback = self._newest()
        return [] if fallback is None else [self._stale(fallback)]

    def _frames_alone(self, now_ns: int) -> list[StepReady]:
        """``detections_required`` false: the images that waited ``sync_slop_ns`` become frames without detections."""
        answered: list[StepReady] = []
        while not self.detections_required and self._images and now_ns - self._images[0][2] >= self.sync_slop_ns:
            stamp_ns, rgb, _ = self._images.popleft()
            self.frames_without_detections += 1
            answered += self._add_frame(Frame(stamp_ns, rgb))
        return answered

    @staticmethod
    def _keep(pending: deque, item: Any) -> Any:
        """Append ``item``; the oldest item it pushes out of the full buffer, if any."""
        dropped = pending[0] if len(pending) == pending.maxlen else None
        pending.append(item)
        return dropped

    def _take_close(self, pending: deque, stamp_ns: int, stamp_of) -> Any:
        """Remove and return the pending item closest to ``stamp_ns`` within the slop, if any."""
        close = [item for item in pending if abs(stamp_of(item) - stamp_ns) <= self.sync_slop_ns]
        if not close:
            return None
        best = min(close, key=lambda item: abs(stamp_of(item) - stamp_ns))
        pending.remove(best)
        return best

    def _add_frame(self, frame: Frame) -> list[StepReady]:
        self.frames.append(frame)
        return self._answer_from_buffer()

    @staticmethod
    def _fits(stamp_ns: int, request: _Request) -> bool:
        if request.at_or_after_ns is not None and stamp_ns < request.at_or_after_ns:
            return False
        return request.newer_than_ns is None or stamp_ns > request.newer_than_ns

    def _answer_from_buffer(self) -> list[StepReady]:
        request = self._request
        if request is None:
            return []
        if not self.needs_image:
            return [self._answer(None)]
        fitting = [frame for frame in self.frames if self._fits(frame.stamp_ns, request)]
        if not fitting:
            return []
        choose = max if self.pick_newest else min
        return [self._answer(choose(fitting, key=lambda frame: frame.stamp_ns))]

    def _newest(self) -> Frame | None:
        """The newest complete frame of this episode, else the newest image still without detections."""
        if self.frames:
            return max(self.frames, key=lambda frame: frame.stamp_ns)
        if self._images:
            stamp_ns, rgb, _ = self._images[-1]
            return Frame(stamp_ns, rgb)
        return None

    def _stale(self, fallback: Frame) -> StepReady:
        """Answer the open request from ``fallback``, the newest frame, saying what was missing: the detections
        of an image that would have fitted, or a fitting image."""
        request = self._request
        waiting = [stamp_ns for stamp_ns, _, _ in self._images if self._fits(stamp_ns, request)]
        if self.needs_detections and self.detections_required and (fallback.detections is None or waiting):
            return self._answer(fallback, NO_DETECTIONS, max(waiting, default=fallback.stamp_ns))
        return self._answer(fallback, NO_NEW_FRAME, request.at_or_after_ns)

    def _answer(self, frame: Frame | None, cause: str = "", missing_ns: int | None = None) -> StepReady:
        assert self._request is not None
        ready = StepReady(self.episode, self._request.step, frame, cause, missing_ns)
        self._request = None
        if frame is not None:
            self._last_used_ns = max(frame.stamp_ns, self._last_used_ns or frame.stamp_ns)
        self.stale_steps += ready.stale
        return ready
