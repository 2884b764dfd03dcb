"""FeedbackStore against real databases: embedded SQLite and a PostgreSQL server."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import inspect

from service.errors import (
    ConflictError,
    InvalidFieldError,
    ServiceUnavailableError,
    UnknownRequestError,
)
from service.feedback.database import current_revision, head_revision, make_engine, migrate
from service.feedback.store import FeedbackInput, FeedbackStore, StatsFilter
from service.feedback.tables import metadata

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)


def answer_row(request_id: str, *, grasps: int = 3, policy: str = "learned",
               name: str = "net", version: str = "1.0") -> dict:
    return {
        "request_id": request_id, "recorded_at": T0, "model_name": name,
        "model_version": version, "model_sha256": "c" * 64, "policy": policy,
        "answer_frame": "base", "num_points": 100, "num_grasps": grasps,
        "params": {"top_k": grasps}, "intrinsics": {"fx": 1.0},
        "camera_to_base": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
        "grasps": [{"rank": r} for r in range(grasps)], "timings_ms": {"total": 1.0},
        "warnings": [], "frame_file": None,
    }


def entry(request_id: str, rank: int = 0, outcome: str = "success",
          tried_at: datetime = T0, **extra) -> FeedbackInput:
    fields = {"reason": None, "vacuum": None, "robot": None, **extra}
    return FeedbackInput(request_id=request_id, rank=rank, outcome=outcome,
                         tried_at=tried_at, **fields)


@pytest.fixture
def store(database_url):
    engine = make_engine(database_url, timeout_s=2.0)
    store = FeedbackStore(engine)
    assert store.migrate()
    yield store
    store.close()


def test_migrations_create_the_schema_of_the_tables_module(database_url):
    engine = make_engine(database_url)
    assert current_revision(engine) is None
    assert migrate(engine) == head_revision()
    assert migrate(engine) == head_revision()  # a second start changes nothing
    inspector = inspect(engine)
    for table in metadata.sorted_tables:
        columns = {c["name"] for c in inspector.get_columns(table.name)}
        assert columns == set(table.columns.keys()), table.name
    uniques = [set(u["column_names"]) for u in inspector.get_unique_constraints("feedback")]
    assert {"request_id", "rank"} in uniques
    engine.dispose()


def test_new_feedback_is_created_and_an_exact_repeat_returns_the_first_row(store):
    store.record_answers([answer_row("r1")])
    first = store.add_feedback(entry("r1", 1, "failure", reason="no_seal", vacuum=-12.5,
                                     robot="cell-3"), T0)
    assert first.created
    again = store.add_feedback(entry("r1", 1, "failure"), T0 + timedelta(seconds=5))
    assert not again.created
    assert again.row == first.row  # same id, same recorded_at: the same body
    answer, rows = store.get_answer("r1")
    assert answer["model_name"] == "net"
    assert [(r.rank, r.outcome, r.reason, r.vacuum, r.robot) for r in rows] == [
        (1, "failure", "no_seal", -12.5, "cell-3")]
    assert rows[0].tried_at == T0 and rows[0].tried_at.tzinfo is not None


def test_another_outcome_for_the_same_rank_is_a_conflict(store):
    store.record_answers([answer_row("r1")])
    store.add_feedback(entry("r1", 0, "success"), T0)
    with pytest.raises(ConflictError, match="already has outcome 'success'"):
        store.add_feedback(entry("r1", 0, "failure"), T0)


def test_unknown_request_and_missing_rank_are_refused(store):
    store.record_answers([answer_row("r1", grasps=2)])
    with pytest.raises(UnknownRequestError):
        store.add_feedback(entry("nope"), T0)
    with pytest.raises(InvalidFieldError, match="ranks 0..1"):
        store.add_feedback(entry("r1", 2), T0)
    with pytest.raises(UnknownRequestError):
        store.get_answer("nope")


def test_recording_an_answer_twice_keeps_the_first(store):
    assert store.record_answers([answer_row("r1", grasps=2)]) == 1
    assert store.record_answers([answer_row("r1", grasps=5), answer_row("r2")]) == 1
    answer, _ = store.get_answer("r1")
    assert answer["num_grasps"] == 2


def test_concurrent_identical_reports_record_one_row(store):
    store.record_answers([answer_row("r1")])
    results, errors = [], []

    def report() -> None:
        try:
            results.append(store.add_feedback(entry("r1", 0, "failure"), T0))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=report) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors
    assert sum(r.created for r in results) == 1
    assert len({r.row.feedback_id for r in results}) == 1


def test_stats_group_by_model_policy_and_rank_within_the_window(store):
    store.record_answers([answer_row("a", policy="learned", version="1.0"),
                          answer_row("b", policy="learned", version="2.0"),
                          answer_row("c", policy="analytic", name="analytic", version="geo")])
    store.add_feedback(entry("a", 0, "failure", tried_at=T0), T0)
    store.add_feedback(entry("a", 1, "success", tried_at=T0 + timedelta(minutes=1)), T0)
    store.add_feedback(entry("b", 0, "success", tried_at=T0 + timedelta(hours=2)), T0)
    store.add_feedback(entry("c", 0, "failure", tried_at=T0 + timedelta(hours=3)), T0)

    everything = store.stats(StatsFilter())
    assert (everything.overall.total, everything.overall.successes) == (4, 2)
    assert everything.overall.success_rate == 0.5
    by_model = {c.key: (c.total, c.successes) for c in everything.by_model}
    assert by_model == {("analytic", "geo", "analytic"): (1, 0), ("net", "1.0", "learned"): (2, 1),
                        ("net", "2.0", "learned"): (1, 1)}
    assert {c.key[0]: c.total for c in everything.by_policy} == {"analytic": 1, "learned": 3}
    assert [(c.key[0], c.total, c.successes) for c in everything.by_rank] == [(0, 3, 1),
                                                                             (1, 1, 1)]
    window = store.stats(StatsFilter(since=T0 + timedelta(minutes=1),
                                     until=T0 + timedelta(hours=3)))
    assert (window.overall.total, window.overall.successes) == (2, 2)
    learned = store.stats(StatsFilter(policy="learned", version="1.0"))
    assert learned.overall.total == 2
    empty = store.stats(StatsFilter(model="nothing"))
    assert empty.overall.total == 0 and empty.overall.success_rate is None
    assert empty.by_model == [] and empty.by_rank == []


def test_recent_outcomes_come_oldest_first(store):
    store.record_answers([answer_row("a")])
    for rank, outcome in enumerate(["failure", "success", "success"]):
        store.add_feedback(entry("a", rank, outcome), T0)
    assert [o[3:] for o in store.recent_outcomes(2)] == [(1, "success"), (2, "success")]


def test_a_locked_sqlite_database_is_unavailable_not_an_error(tmp_path):
    url = f"sqlite:///{(tmp_path / 'db.sqlite3').as_posix()}"
    store = FeedbackStore(make_engine(url, timeout_s=0.2), retry_after_s=3)
    assert store.migrate()
    store.record_answers([answer_row("r1")])
    import sqlite3

    holder = sqlite3.connect(tmp_path / "db.sqlite3", isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        with pytest.raises(ServiceUnavailableError) as caught:
            store.add_feedback(entry("r1"), T0)
        assert caught.value.code == "database_unavailable"
        assert caught.value.retry_after_s == 3
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert store.add_feedback(entry("r1"), T0).created
    store.close()


def test_a_database_that_cannot_be_reached_is_unavailable(tmp_path):
    # Nothing listens on port 9 of loopback (discard): the connection is refused.
    store = FeedbackStore(make_engine("postgresql+psycopg://u@127.0.0.1:9/db", timeout_s=1.0))
    assert not store.migrate()
    assert store.last_error
    with pytest.raises(ServiceUnavailableError, match="not migrated"):
        store.stats(StatsFilter())


def test_a_full_sqlite_database_is_unavailable_and_recovers(tmp_path):
    """SQLite's "database or disk is full" (here a page cap, as a full disk gives it)
    answers 503 with Retry-After; nothing already committed is lost."""
    from sqlalchemy import event

    url = f"sqlite:///{(tmp_path / 'db.sqlite3').as_posix()}"
    engine = make_engine(url, timeout_s=1.0)
    store = FeedbackStore(engine, retry_after_s=2)
    assert store.migrate()
    store.record_answers([answer_row("kept")])
    assert store.add_feedback(entry("kept"), T0).created
    cap = {"pages": 0}

    @event.listens_for(engine, "connect")
    def _cap(dbapi_connection, _record):  # every new connection gets the cap
        if cap["pages"]:
            dbapi_connection.execute(f"PRAGMA max_page_count = {cap['pages']}")

    with engine.connect() as connection:
        pages = connection.exec_driver_sql("PRAGMA page_count").scalar()
    cap["pages"] = int(pages)
    engine.dispose()  # reconnect with the cap
    big = [answer_row(f"r{i}", grasps=200) for i in range(50)]
    with pytest.raises(ServiceUnavailableError) as caught:
        store.record_answers(big)
    assert caught.value.code == "database_unavailable"
    assert caught.value.retry_after_s == 2
    assert "full" in str(caught.value)
    # Reads still answer, and what was committed before is there.
    answer, feedback = store.get_answer("kept")
    assert answer["request_id"] == "kept" and len(feedback) == 1
    # Space again (the cap lifted): writes go through.
    cap["pages"] = 0
    engine.dispose()
    assert store.record_answers(big[:2]) == 2
    store.close()
