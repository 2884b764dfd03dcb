"""The feedback endpoints through the real app, on SQLite and on a real PostgreSQL."""

from __future__ import annotations

import sqlite3
import time
from datetime import UTC, datetime

import pytest


@pytest.fixture
def settings_for(h, tmp_path, database_url):
    models = tmp_path / "models"  # the probe loader takes any directory as its model
    models.mkdir()
    (models / "manifest.json").write_text("{}")

    def make(**changes):
        return h.Settings(data_dir=tmp_path / "data", database_url=database_url,
                          model_dir=models, default_policy="analytic", **changes)

    return make


def predict(client, h, **options) -> dict:
    response = client.post("/v1/predict", json=h.json_request(**options))
    assert response.status_code == 200, response.text
    return response.json()


def report(client, request_id: str, rank: int = 0, outcome: str = "success", **extra):
    return client.post("/v1/feedback", json={"request_id": request_id, "rank": rank,
                                             "outcome": outcome, **extra})


def test_feedback_is_created_then_repeats_are_idempotent(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        answer = predict(client, h)
        first = report(client, answer["request_id"], 0, "failure", reason="no_seal",
                       vacuum=-3.5, robot="cell-1", tried_at="2026-03-01T12:00:00+01:00")
        assert first.status_code == 201, first.text
        body = first.json()
        assert set(body) == {"feedback_id", "request_id", "rank", "outcome", "recorded_at"}
        assert (body["request_id"], body["rank"], body["outcome"]) == (
            answer["request_id"], 0, "failure")
        repeat = report(client, answer["request_id"], 0, "failure")
        assert repeat.status_code == 200 and repeat.json() == body


def test_a_contradicting_outcome_is_a_conflict(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        answer = predict(client, h)
        assert report(client, answer["request_id"], 0, "success").status_code == 201
        h.assert_error(report(client, answer["request_id"], 0, "failure"), 409, "conflict",
                       names="already has outcome 'success'")


def test_an_unknown_request_id_is_404(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        h.assert_error(report(client, "never-answered"), 404, "unknown_request",
                       names="request_id")
        h.assert_error(client.get("/v1/requests/never-answered"), 404, "unknown_request")


@pytest.mark.parametrize(("field", "value", "names"), [
    ("outcome", "maybe", "outcome"),
    ("rank", -1, "rank"),
    ("reason", "gremlins", "reason"),
    ("tried_at", "yesterday", "tried_at"),
    ("robot", "", "robot"),
    ("colour", "red", "colour"),
])
def test_invalid_fields_are_422_naming_the_field(h, settings_for, field, value, names):
    with h.probe_client(settings_for()) as (client, _):
        answer = predict(client, h)
        body = {"request_id": answer["request_id"], "rank": 0, "outcome": "success",
                field: value}
        h.assert_error(client.post("/v1/feedback", json=body), 422, "invalid_field",
                       names=names)


def test_a_rank_the_answer_did_not_have_is_422(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        answer = predict(client, h)
        assert len(answer["grasps"]) == 1
        h.assert_error(report(client, answer["request_id"], 1), 422, "invalid_field",
                       names="rank")


def test_feedback_needs_the_api_key_like_predict(h, settings_for):
    with h.probe_client(settings_for(auth_enabled=True, api_keys=[h.API_KEY])) as (client, _):
        headers = {"Authorization": f"Bearer {h.API_KEY}"}
        response = client.post("/v1/predict", json=h.json_request(), headers=headers)
        request_id = response.json()["request_id"]
        body = {"request_id": request_id, "rank": 0, "outcome": "success"}
        h.assert_error(client.post("/v1/feedback", json=body), 401, "unauthorized")
        h.assert_error(client.get("/v1/feedback/stats"), 401, "unauthorized")
        h.assert_error(client.get(f"/v1/requests/{request_id}"), 401, "unauthorized")
        assert client.post("/v1/feedback", json=body,
                           headers={"X-API-Key": h.API_KEY}).status_code == 201
        assert client.get("/v1/feedback/stats", headers=headers).status_code == 200


def test_the_recorded_answer_is_the_predict_answer_with_its_feedback(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        answer = predict(client, h, top_k=3, min_separation=0.02)
        report(client, answer["request_id"], 0, "failure", reason="dropped")
        recorded = client.get(f"/v1/requests/{answer['request_id']}")
        assert recorded.status_code == 200, recorded.text
        body = recorded.json()
        for field in ("grasps", "frame", "model", "policy", "request_id", "timings_ms",
                      "num_points", "warnings"):
            assert body[field] == answer[field], field
        assert body["request"]["intrinsics"] == h.INTRINSICS | {"skew": 0.0}
        assert body["request"]["top_k"] == 3 and body["request"]["min_separation"] == 0.02
        assert [(f["rank"], f["outcome"], f["reason"]) for f in body["feedback"]] == [
            (0, "failure", "dropped")]
        assert body["frame_recorded"] is False


def test_the_caller_request_id_is_the_key_of_the_record(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        response = client.post("/v1/predict", json=h.json_request(),
                               headers={"X-Request-ID": "cell-7:pick-0042"})
        assert response.status_code == 200
        assert report(client, "cell-7:pick-0042").status_code == 201


def test_stats_count_by_model_policy_and_rank_over_a_window(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        analytic = predict(client, h, policy="analytic")
        learned = predict(client, h, policy="learned")
        report(client, analytic["request_id"], 0, "failure", tried_at="2026-03-01T10:00:00Z")
        report(client, learned["request_id"], 0, "success", tried_at="2026-03-01T11:00:00Z")
        stats = client.get("/v1/feedback/stats").json()
        assert (stats["total"], stats["successes"], stats["success_rate"]) == (2, 1, 0.5)
        by_model = {(m["name"], m["version"], m["policy"]): (m["total"], m["success_rate"])
                    for m in stats["by_model"]}
        assert by_model == {(h.ANALYTIC_ID.name, h.ANALYTIC_ID.version, "analytic"): (1, 0.0),
                            (h.LEARNED_ID.name, h.LEARNED_ID.version, "learned"): (1, 1.0)}
        assert stats["by_rank"] == [{"rank": 0, "total": 2, "successes": 1,
                                     "success_rate": 0.5}]
        late = client.get("/v1/feedback/stats",
                          params={"since": "2026-03-01T10:30:00Z"}).json()
        assert (late["total"], late["successes"]) == (1, 1)
        only = client.get("/v1/feedback/stats", params={"policy": "analytic"}).json()
        assert only["total"] == 1 and only["by_policy"][0]["policy"] == "analytic"
        none = client.get("/v1/feedback/stats", params={"model": "nothing"}).json()
        assert none["total"] == 0 and none["success_rate"] is None
        h.assert_error(client.get("/v1/feedback/stats", params={"since": "soon"}), 422,
                       "invalid_field", names="since")


def test_outcomes_are_counted_in_the_metrics(h, settings_for):
    with h.probe_client(settings_for(feedback_window=2)) as (client, _):
        for outcome in ("failure", "success", "success"):
            answer = predict(client, h, policy="learned")
            report(client, answer["request_id"], 0, outcome)
        report(client, answer["request_id"], 0, "success")  # a repeat counts nothing
        text = client.get("/metrics").text
        labels = (f'name="{h.LEARNED_ID.name}",outcome="success",policy="learned",rank="0",'
                  f'version="{h.LEARNED_ID.version}"')
        assert f"suction_grasp_feedback_outcomes_total{{{labels}}} 2.0" in text
        gauge = (f'suction_grasp_feedback_success_rate{{name="{h.LEARNED_ID.name}",'
                 f'policy="learned",version="{h.LEARNED_ID.version}",window="2"}} 1.0')
        assert gauge in text
        assert "suction_grasp_answers_recorded_total 3.0" in text


def test_the_success_rate_gauge_is_seeded_from_the_database_on_restart(h, settings_for):
    settings = settings_for()
    with h.probe_client(settings) as (client, _):
        for outcome in ("failure", "success"):
            report(client, predict(client, h)["request_id"], 0, outcome)
    with h.probe_client(settings) as (client, _):
        text = client.get("/metrics").text
        assert 'suction_grasp_feedback_success_rate{name="analytic"' in text
        (line,) = [x for x in text.splitlines()
                   if x.startswith("suction_grasp_feedback_success_rate{")]
        assert line.endswith(" 0.5")
        assert client.get("/v1/feedback/stats").json()["total"] == 2


def test_without_answer_recording_feedback_has_nothing_to_refer_to(h, settings_for):
    with h.probe_client(settings_for(record_answers=False)) as (client, _):
        h.assert_error(report(client, predict(client, h)["request_id"]), 404,
                       "unknown_request")


def test_failures_mode_keeps_the_frames_of_failed_picks_only(h, settings_for, tmp_path):
    with h.probe_client(settings_for(record_frames="failures")) as (client, _):
        failed = predict(client, h)
        picked = predict(client, h)
        report(client, failed["request_id"], 0, "failure")
        report(client, picked["request_id"], 0, "success")
        assert client.get(f"/v1/requests/{failed['request_id']}").json()["frame_recorded"]
        assert not client.get(f"/v1/requests/{picked['request_id']}").json()[
            "frame_recorded"]
    files = sorted(p.name for p in (tmp_path / "data" / "frames").rglob("*.npz"))
    assert files == [f"{failed['request_id']}.npz"]


def test_all_mode_keeps_every_frame(h, settings_for, tmp_path):
    with h.probe_client(settings_for(record_frames="all")) as (client, _):
        ids = [predict(client, h)["request_id"] for _ in range(3)]
        assert all(client.get(f"/v1/requests/{i}").json()["frame_recorded"] for i in ids)
    assert len(list((tmp_path / "data" / "frames").rglob("*.npz"))) == 3


def test_recorded_at_is_utc(h, settings_for):
    with h.probe_client(settings_for()) as (client, _):
        body = report(client, predict(client, h)["request_id"]).json()
        recorded = datetime.fromisoformat(body["recorded_at"])
        assert recorded.utcoffset() is not None and recorded.utcoffset().total_seconds() == 0
        assert abs((datetime.now(UTC) - recorded).total_seconds()) < 60


def test_a_locked_database_is_503_with_retry_after_while_predict_answers(h, tmp_path):
    settings = h.Settings(data_dir=tmp_path, database_timeout_s=0.2, retry_after_s=2)
    with h.probe_client(settings) as (client, _):
        answer = predict(client, h)
        assert client.get(f"/v1/requests/{answer['request_id']}").status_code == 200
        holder = sqlite3.connect(tmp_path / "suction-grasp.sqlite3", isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
        try:
            response = report(client, answer["request_id"])
            h.assert_error(response, 503, "database_unavailable")
            assert response.headers["Retry-After"] == "2"
            # WAL: readers go on while a writer holds the lock.
            assert client.get("/v1/feedback/stats").status_code == 200
            assert client.post("/v1/predict", json=h.json_request()).status_code == 200
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert report(client, answer["request_id"]).status_code == 201


def _drained(client) -> None:
    recorder = client.app.state.feedback.recorder
    deadline = time.monotonic() + 10
    while recorder.pending_count():
        assert time.monotonic() < deadline, "answers not written"
        time.sleep(0.01)


def test_two_replicas_on_one_postgres_give_the_same_stats_as_one(h, tmp_path, postgres_url):
    first = h.Settings(data_dir=tmp_path / "a", database_url=postgres_url)
    second = h.Settings(data_dir=tmp_path / "b", database_url=postgres_url)
    with h.probe_client(first) as (a, _), h.probe_client(second) as (b, _):
        answers = [predict(a if i % 2 else b, h)["request_id"] for i in range(6)]
        _drained(a)
        _drained(b)
        for i, request_id in enumerate(answers):  # each reported to the other replica
            replica = b if i % 2 else a
            outcome = "success" if i % 3 else "failure"
            assert report(replica, request_id, 0, outcome).status_code == 201
            assert report(a if i % 2 else b, request_id, 0, outcome).status_code == 200
        stats_a = a.get("/v1/feedback/stats").json()
        stats_b = b.get("/v1/feedback/stats").json()
    assert stats_a == stats_b
    assert (stats_a["total"], stats_a["successes"]) == (6, 4)


def test_postgres_down_is_503_while_predict_answers_then_it_recovers(h, tmp_path,
                                                                     private_postgres):
    url = private_postgres.create_database()
    settings = h.Settings(data_dir=tmp_path, database_url=url, database_timeout_s=1.0,
                          retry_after_s=2)
    with h.probe_client(settings) as (client, _):
        before = predict(client, h)
        assert report(client, before["request_id"]).status_code == 201
        private_postgres.stop("immediate")
        during = predict(client, h)  # answered; its record waits in the queue
        response = report(client, during["request_id"])
        h.assert_error(response, 503, "database_unavailable")
        assert response.headers["Retry-After"] == "2"
        h.assert_error(client.get("/v1/feedback/stats"), 503, "database_unavailable")
        h.assert_error(client.get(f"/v1/requests/{before['request_id']}"), 503,
                       "database_unavailable")
        private_postgres.start()
        deadline = time.monotonic() + 20
        while (status := report(client, during["request_id"]).status_code) == 503:
            assert time.monotonic() < deadline, "feedback did not recover"
            time.sleep(0.2)
        assert status == 201
        stats = client.get("/v1/feedback/stats").json()
        assert stats["total"] == 2
