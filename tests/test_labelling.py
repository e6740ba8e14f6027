"""The label database and the labelling page's API (Starlette's test client)."""

import json
import sqlite3

import pytest
import torch
from starlette.testclient import TestClient
from tensordict import TensorDict

from torchrl_pref.labelling import AnswerError, LabelDB, LabelServer, QueryArchive, make_app
from torchrl_pref.labelling.server import MAX_BODY_BYTES


def publish_round(db, archive, n=3, steps=4, round_index=None):
    round_index = db.next_round() if round_index is None else round_index
    pixels = torch.randint(0, 255, (n, 2, steps, 1, 16, 16), dtype=torch.uint8)
    archive.save_round(round_index, TensorDict({("segments", "pixels"): pixels}, [n]))
    return db.publish(round_index, [(10 * i, 10 * i + 5) for i in range(n)], steps), pixels


@pytest.fixture
def setup(tmp_path):
    db = LabelDB(tmp_path / "labels.sqlite")
    archive = QueryArchive(tmp_path / "queries")
    yield db, archive, TestClient(make_app(db, archive))
    db.close()


def answer(client, query_id, choice="left", annotator="ada", **kw):
    body = {"query_id": query_id, "choice": choice, "annotator": annotator, **kw}
    return client.post("/api/answer", json=body)


def test_publish_then_answer_every_kind(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=4)
    for choice in ("left", "right", "equal", "skip"):
        nxt = client.get("/api/next", params={"annotator": "ada"}).json()
        assert nxt["query"]["id"] == queries[["left", "right", "equal", "skip"].index(choice)].id
        reply = answer(client, nxt["query"]["id"], choice, shown_at=1.0)
        assert reply.status_code == 200 and reply.json()["saved"] is True
    assert db.round_labels(0) == {0: [0.0], 1: [1.0], 2: [0.5], 3: []}
    assert db.round_done(0)
    state = client.get("/api/next", params={"annotator": "ada"}).json()
    assert state["query"] is None and state["progress"]["answered_open"] == 4


def test_undo_reopens_the_query_for_the_same_labeller(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=2)
    answer(client, queries[0].id, "left")
    undone = client.post("/api/undo", json={"annotator": "ada"})
    assert undone.status_code == 200 and undone.json()["undone"] == queries[0].id
    assert db.round_labels(0)[0] == []
    nxt = client.get("/api/next", params={"annotator": "ada"}).json()["query"]
    assert nxt["id"] == queries[0].id  # shown again first
    assert answer(client, queries[0].id, "right").status_code == 200
    assert db.round_labels(0)[0] == [1.0]
    exported = [json.loads(line) for line in db.export("jsonl").splitlines()]
    assert [(e["choice"], e["undone_at"] is not None) for e in exported] == [
        ("left", True),
        ("right", False),
    ]


def test_undo_with_nothing_to_undo_is_refused(setup):
    _, _, client = setup
    reply = client.post("/api/undo", json={"annotator": "ada"})
    assert reply.status_code == 409 and "no answer" in reply.json()["error"]


def test_double_answer_and_closed_round_are_refused(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=2)
    assert answer(client, queries[0].id).status_code == 200
    again = answer(client, queries[0].id, "right")
    assert again.status_code == 409 and "already answered" in again.json()["error"]
    other = answer(client, queries[0].id, "right", annotator="bob")
    assert other.status_code == 409 and "all its answers" in other.json()["error"]
    db.close_round(0)
    closed = answer(client, queries[1].id)
    assert closed.status_code == 409 and "closed" in closed.json()["error"]
    assert db.round_labels(0) == {0: [0.0], 1: []}


@pytest.mark.parametrize(
    "body, status, words",
    [
        ({"query_id": 0, "choice": "middle", "annotator": "ada"}, 400, "choice must be one of"),
        ({"query_id": "0", "choice": "left", "annotator": "ada"}, 400, "query_id"),
        ({"query_id": 0, "choice": "left", "annotator": ""}, 400, "annotator"),
        ({"query_id": 0, "choice": "left", "annotator": "a" * 65}, 400, "annotator"),
        ({"query_id": 0, "choice": "left", "annotator": "ada", "shown_at": "x"}, 400, "shown_at"),
        ({"query_id": 99, "choice": "left", "annotator": "ada"}, 404, "unknown query 99"),
    ],
)
def test_bad_answers_get_a_clear_error(setup, body, status, words):
    db, archive, client = setup
    publish_round(db, archive, n=1)
    reply = client.post("/api/answer", json=body)
    assert reply.status_code == status and words in reply.json()["error"]
    assert db.round_labels(0) == {0: []}


def test_malformed_and_oversized_bodies(setup):
    db, archive, client = setup
    publish_round(db, archive, n=1)
    bad = client.post("/api/answer", content=b"{not json", headers={"content-type": "text/plain"})
    assert bad.status_code == 400 and "not JSON" in bad.json()["error"]
    big = client.post("/api/answer", content=b"x" * (MAX_BODY_BYTES + 1))
    assert big.status_code == 413
    assert client.post("/api/answer", content=b"[1, 2]").status_code == 400


def test_token_is_required_when_set(tmp_path):
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    queries, _ = publish_round(db, archive, n=1)
    client = TestClient(make_app(db, archive, token="s3cret"))
    for path in ("/", "/api/next?annotator=ada", f"/clips/{queries[0].id}"):
        refused = client.get(path)
        assert refused.status_code == 403 and "token" in refused.json()["error"]
    assert client.get("/api/next?annotator=ada&token=wrong").status_code == 403
    assert client.get("/api/next?annotator=ada&token=s3cret").status_code == 200
    ok = client.post(
        "/api/answer",
        json={"query_id": queries[0].id, "choice": "left", "annotator": "ada"},
        headers={"X-Label-Token": "s3cret"},
    )
    assert ok.status_code == 200


def test_binding_beyond_localhost_needs_a_token(tmp_path):
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    with pytest.raises(ValueError, match="token"):
        LabelServer(db, archive, host="0.0.0.0", port=0)


def test_clips_are_found_by_query_id_only(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=2)
    clip = client.get(f"/clips/{queries[1].id}")
    assert clip.status_code == 200 and clip.headers["content-type"] == "video/mp4"
    assert clip.content[4:8] == b"ftyp"  # an mp4
    assert (archive.root / "clips" / f"{queries[1].id}.mp4").exists()  # rendered once, kept
    assert client.get("/clips/7").status_code == 404
    assert client.get("/clips/..%2F..%2Flabels.sqlite").status_code == 404
    assert client.get("/clips/../labels.sqlite").status_code == 404


def test_each_query_goes_to_one_labeller_unless_more_answers_are_wanted(tmp_path):
    db = LabelDB(tmp_path / "l.sqlite")
    db.publish(0, [(0, 1), (2, 3)], length=4)
    first, second = db.next_query("ada"), db.next_query("bob")
    assert first.id != second.id  # leased apart
    assert db.next_query("cy") is None
    db.close_round(0)
    db.publish(1, [(4, 5)], length=4, answers_needed=2)
    shared = db.next_query("ada")
    assert shared.round == 1 and db.next_query("bob").id == shared.id
    db.answer(shared.id, "ada", "left")
    db.answer(shared.id, "bob", "right")
    assert db.round_labels(1) == {0: [0.0, 1.0]}
    with pytest.raises(AnswerError, match="all its answers"):
        db.answer(shared.id, "cy", "left")


def test_export_csv_names_the_segments(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=2)
    answer(client, queries[1].id, "equal", annotator="bob", shown_at=5.0)
    lines = client.get("/api/export", params={"format": "csv"}).text.splitlines()
    header = lines[0].split(",")
    row = dict(zip(header, lines[1].split(","), strict=True))
    assert row["annotator"] == "bob" and row["choice"] == "equal" and row["shown_at"] == "5.0"
    assert (row["segment0_first_step"], row["segment1_first_step"]) == ("10", "15")
    assert client.get("/api/export", params={"format": "xml"}).status_code == 400


def test_export_csv_neutralises_spreadsheet_formulas(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=1)
    answer(client, queries[0].id, "left", annotator='=HYPERLINK("http://evil.example")')
    row = client.get("/api/export", params={"format": "csv"}).text.splitlines()[1]
    assert "'=HYPERLINK" in row and ",=HYPERLINK" not in row
    assert '"annotator": "=HYPERLINK' in client.get("/api/export?format=jsonl").text  # data kept


def test_database_is_wal_and_answers_survive_a_new_connection(tmp_path):
    db = LabelDB(tmp_path / "l.sqlite")
    db.publish(0, [(0, 1)], length=4)
    db.answer(0, "ada", "right")
    raw = sqlite3.connect(tmp_path / "l.sqlite")
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert raw.execute("SELECT choice FROM answers").fetchall() == [("right",)]


def test_a_busy_port_is_named_in_the_error(tmp_path):
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    first = LabelServer(db, archive, port=0).start()
    try:
        with pytest.raises(OSError, match=rf"127.0.0.1:{first.port}.*teacher.port"):
            LabelServer(db, archive, port=first.port)
    finally:
        first.stop()
