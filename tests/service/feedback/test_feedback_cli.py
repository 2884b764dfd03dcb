"""``suction-grasp feedback stats`` on a database the service wrote."""

from __future__ import annotations

import json

from clients import cli
from service.feedback.database import make_engine
from service.feedback.store import FeedbackStore


def _fill(data_dir) -> None:
    from test_store import T0, answer_row, entry

    store = FeedbackStore(make_engine(f"sqlite:///{data_dir / 'suction-grasp.sqlite3'}"))
    assert store.migrate()
    store.record_answers([answer_row("a", policy="learned"),
                          answer_row("b", policy="analytic", name="analytic", version="geo")])
    store.add_feedback(entry("a", 0, "success"), T0)
    store.add_feedback(entry("a", 1, "failure"), T0)
    store.add_feedback(entry("b", 0, "failure"), T0)
    store.close()


def test_stats_prints_the_table_of_the_endpoint(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(__import__("pathlib").Path(__file__).parent))
    _fill(tmp_path)
    assert cli.main(["feedback", "stats", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "tries 3, successes 1, success rate 33.3 %" in out
    assert any(line.split()[:3] == ["net", "1.0", "learned"] and line.split()[3:5] == ["2", "1"]
               for line in out.splitlines())
    assert cli.main(["feedback", "stats", "--data-dir", str(tmp_path), "--policy",
                     "analytic", "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert (stats["total"], stats["successes"], stats["success_rate"]) == (1, 0, 0.0)


def test_stats_without_a_database_says_where_it_looked(tmp_path, capsys):
    code = cli.main(["feedback", "stats", "--data-dir", str(tmp_path / "absent")])
    assert code != 0
    assert "no feedback database" in capsys.readouterr().err
