"""The background answer writer over a real SQLite database."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from service import schemas
from service.errors import ServiceUnavailableError
from service.feedback.database import make_engine
from service.feedback.frames import FrameHold, FrameStore
from service.feedback.recorder import AnswerRecorder
from service.feedback.store import FeedbackStore

INTRINSICS = schemas.Intrinsics(fx=10.0, fy=10.0, cx=3.5, cy=2.5, width=8, height=6)
WAIT_S = 10.0


def response(request_id: str, grasps: int = 2) -> schemas.PredictResponse:
    return schemas.PredictResponse(
        grasps=[schemas.Grasp(rank=r, score=0.5, position=[0.0, 0.0, 0.5],
                              approach=[0.0, 0.0, 1.0], normal=[0.0, 0.0, -1.0],
                              quaternion=[0.0, 0.0, 0.0, 1.0], pixel=[1.0, 2.0])
                for r in range(grasps)],
        frame="camera", model=schemas.ModelRef(name="m", version="1", sha256="d" * 64),
        policy="analytic", request_id=request_id, timings_ms={"total": 3.0}, num_points=7,
    )


OPTIONS = schemas.PredictOptions(intrinsics=INTRINSICS, top_k=2, min_separation=0.01)
DEPTH = np.full((6, 8), 0.5, np.float32)


class BlockingStore(FeedbackStore):
    """A real store whose writes wait for ``gate`` (and fail while ``down``)."""

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.gate = threading.Event()
        self.gate.set()
        self.down = False

    def record_answers(self, rows):
        self.gate.wait(WAIT_S)
        if self.down:
            raise self.unavailable("test: down")
        return super().record_answers(rows)


@pytest.fixture
def store(tmp_path):
    store = BlockingStore(make_engine(f"sqlite:///{tmp_path / 'db.sqlite3'}"))
    assert store.migrate()
    yield store
    store.close()


def wait_until(condition, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_submitted_answers_are_written_with_what_was_asked(store):
    recorder = AnswerRecorder(store, frames=None, hold=None, mode="off", max_pending=10,
                              retry_s=0.05)
    recorder.start()
    assert recorder.submit(response("r1"), OPTIONS, DEPTH, None)
    wait_until(lambda: recorder.written == 1)
    row, feedback = store.get_answer("r1")
    assert row["num_grasps"] == 2 and feedback == []
    assert row["params"]["min_separation"] == 0.01 and row["params"]["mask"] is False
    assert row["intrinsics"]["fx"] == 10.0
    assert row["grasps"][1]["rank"] == 1
    recorder.close()


def test_a_full_queue_drops_new_answers_instead_of_waiting(store):
    store.gate.clear()
    recorder = AnswerRecorder(store, frames=None, hold=None, mode="off", max_pending=2,
                              retry_s=0.05)
    recorder.start()
    started = time.perf_counter()
    results = [recorder.submit(response(f"r{i}"), OPTIONS) for i in range(5)]
    assert time.perf_counter() - started < 0.5
    assert results.count(True) == 2 and recorder.dropped == 3
    store.gate.set()
    wait_until(lambda: recorder.pending_count() == 0)
    recorder.close()


def test_materialize_writes_a_queued_answer_at_once(store):
    recorder = AnswerRecorder(store, frames=None, hold=None, mode="off", max_pending=10,
                              retry_s=0.05)  # never started: only materialize writes
    recorder.submit(response("r1"), OPTIONS)
    recorder.materialize("r1")
    assert store.get_answer("r1")[0]["request_id"] == "r1"
    recorder.materialize("never-given")  # nothing queued: nothing to do
    assert recorder.pending_count() == 0


def test_answers_wait_while_the_database_is_down_and_are_written_after(store):
    store.down = True
    recorder = AnswerRecorder(store, frames=None, hold=None, mode="off", max_pending=10,
                              retry_s=0.02)
    recorder.start()
    recorder.submit(response("r1"), OPTIONS)
    with pytest.raises(ServiceUnavailableError):
        recorder.materialize("r1")
    assert recorder.pending_count() == 1
    store.down = False
    wait_until(lambda: recorder.pending_count() == 0)
    assert store.get_answer("r1")[0]["request_id"] == "r1"
    recorder.close()


def test_close_writes_what_is_queued(store):
    recorder = AnswerRecorder(store, frames=None, hold=None, mode="off", max_pending=100,
                              retry_s=0.02)
    recorder.start()
    for i in range(50):
        recorder.submit(response(f"r{i}"), OPTIONS)
    recorder.close()
    assert recorder.written == 50
    assert not recorder.submit(response("late"), OPTIONS)


def test_frames_are_written_in_all_mode_and_held_in_failures_mode(store, tmp_path):
    frames = FrameStore(tmp_path / "frames", 10**7)
    everything = AnswerRecorder(store, frames=frames, hold=None, mode="all", max_pending=10,
                                retry_s=0.02)
    everything.submit(response("all-1"), OPTIONS, DEPTH, None)
    everything.materialize("all-1")
    row, _ = store.get_answer("all-1")
    assert frames.exists(row["frame_file"])

    hold = FrameHold(60.0, 10**7)
    failures = AnswerRecorder(store, frames=frames, hold=hold, mode="failures",
                              max_pending=10, retry_s=0.02)
    failures.submit(response("held-1"), OPTIONS, DEPTH, None)
    failures.materialize("held-1")
    assert store.get_answer("held-1")[0]["frame_file"] is None
    held = hold.pop("held-1")
    assert held is not None and held[1].K[0, 0] == 10.0
