"""The label database and the labelling page's API (Starlette's test client)."""

import base64
import hashlib
import json
import os
import resource
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import httpx2
import pytest
import torch
from starlette.testclient import TestClient
from tensordict import TensorDict

from torchrl_pref.labelling import AnswerError, LabelDB, LabelServer, QueryArchive, make_app
from torchrl_pref.labelling.server import MAX_BODY_BYTES, SESSION_COOKIE


def publish_round(db, archive, n=3, steps=4, round_index=None):
    round_index = db.next_round() if round_index is None else round_index
    pixels = torch.randint(0, 255, (n, 2, steps, 1, 16, 16), dtype=torch.uint8)
    archive.save_round(round_index, TensorDict({("segments", "pixels"): pixels}, [n]))
    return db.publish(round_index, [(10 * i, 10 * i + 5) for i in range(n)], steps), pixels


@pytest.fixture
def setup(tmp_path):
    db = LabelDB(tmp_path / "labels.sqlite")
    archive = QueryArchive(tmp_path / "queries")
    yield db, archive, TestClient(make_app(db, archive), base_url="http://localhost")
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
    as_json = {"content-type": "application/json"}
    bad = client.post("/api/answer", content=b"{not json", headers=as_json)
    assert bad.status_code == 400 and "not JSON" in bad.json()["error"]
    big = client.post("/api/answer", content=b"x" * (MAX_BODY_BYTES + 1), headers=as_json)
    assert big.status_code == 413
    assert client.post("/api/answer", content=b"[1, 2]", headers=as_json).status_code == 400


def test_token_is_required_when_set(tmp_path):
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    queries, _ = publish_round(db, archive, n=1)
    client = TestClient(make_app(db, archive, token="s3cret"), base_url="http://localhost")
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
    with pytest.raises(ValueError, match="needs a token"):
        LabelServer(db, archive, host="0.0.0.0", port=0, token="")


def test_the_server_draws_a_token_by_default_and_its_url_carries_it(tmp_path):
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    server = LabelServer(db, archive, port=0).start()
    try:
        assert server.token and len(server.token) >= 16
        assert server.url.endswith(f"/?token={server.token}")
        base = server.url.split("/?")[0]
        with httpx2.Client() as client:
            assert client.get(base + "/api/export").status_code == 403  # without the token
            assert client.get(server.url).status_code == 200
            rebound = client.get(server.url, headers={"Host": f"evil.example:{server.port}"})
            assert rebound.status_code == 403 and "evil.example" in rebound.json()["error"]
    finally:
        server.stop()
    open_server = LabelServer(db, archive, port=0, token="")
    assert open_server.token is None and open_server.url.endswith("/")
    open_server._socket.close()


def test_a_foreign_host_header_cannot_read_the_answers(setup):
    """Measured before: a foreign Host (DNS rebinding) read /api/export."""
    db, archive, client = setup
    publish_round(db, archive, n=1)
    for host in ("evil.example", "evil.example:8765", "127.0.0.1.evil.example", "[::2]:80"):
        refused = client.get("/api/export", headers={"Host": host})
        assert refused.status_code == 403 and "Host" in refused.json()["error"]
    for host in ("localhost:8765", "127.0.0.1", "[::1]:8765"):
        assert client.get("/api/export", headers={"Host": host}).status_code == 200


@pytest.mark.parametrize(
    "headers, status, words",
    [
        ({"Origin": "http://evil.example"}, 403, "Origin"),
        ({"Origin": "null"}, 403, "Origin"),
        ({"Sec-Fetch-Site": "cross-site"}, 403, "Sec-Fetch-Site"),
        ({"Content-Type": "text/plain"}, 415, "application/json"),
        ({"Content-Type": "application/x-www-form-urlencoded"}, 415, "application/json"),
        ({"Content-Type": "multipart/form-data; boundary=x"}, 415, "application/json"),
    ],
)
def test_cross_site_and_non_json_posts_are_refused(setup, headers, status, words):
    """Measured before: a text/plain POST with Origin http://evil.example saved an answer."""
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=1)
    body = json.dumps({"query_id": queries[0].id, "choice": "left", "annotator": "ada"})
    sent = {"Content-Type": "application/json", **headers}
    reply = client.post("/api/answer", content=body, headers=sent)
    assert reply.status_code == status and words in reply.json()["error"]
    assert db.round_labels(0) == {0: []}
    same = {"Content-Type": "application/json", "Origin": "http://localhost"}
    assert client.post("/api/answer", content=body, headers=same).status_code == 200


def test_undo_only_takes_back_this_browser_s_answers(setup):
    db, archive, _ = setup
    queries, _ = publish_round(db, archive, n=2)
    app = make_app(db, archive)
    ada, intruder = (TestClient(app, base_url="http://localhost") for _ in range(2))
    assert answer(ada, queries[0].id, "left").status_code == 200
    stolen = intruder.post("/api/undo", json={"annotator": "ada"})  # same name, other browser
    assert stolen.status_code == 409 and "in this browser session" in stolen.json()["error"]
    assert db.round_labels(0)[0] == [0.0]
    assert ada.post("/api/undo", json={"annotator": "ada"}).json()["undone"] == queries[0].id
    cookie = ada.cookies.get(SESSION_COOKIE)
    assert cookie and cookie not in db.export("csv") + db.export("jsonl")  # kept hashed


def assert_a_real_labeller_gets_every_query(app, queries):
    real = TestClient(app, base_url="http://localhost")
    seen = set()
    for _ in queries:
        query = real.get("/api/next", params={"annotator": "ada"}).json()["query"]
        assert query is not None
        seen.add(query["id"])
        assert answer(real, query["id"], "right").status_code == 200
    assert seen == {q.id for q in queries}


def test_made_up_names_and_sessions_cannot_hold_every_query(setup):
    """Measured before: 66 /api/next calls with made-up names blocked a labeller for 300 s."""
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=3)
    for i in range(66):  # one browser, many names: it holds one lease at a time
        assert client.get("/api/next", params={"annotator": f"bot{i}"}).status_code == 200
    for i in range(66):  # new cookie-less sessions that never answer hold nothing firmly
        fresh = TestClient(make_app(db, archive), base_url="http://localhost")
        fresh.get("/api/next", params={"annotator": f"ghost{i}"})
    assert_a_real_labeller_gets_every_query(make_app(db, archive), queries)


def test_sessions_that_answer_and_undo_hold_no_query_from_others(setup):
    """Measured before: six such sessions kept a real labeller from every query for 300 s."""
    db, archive, _ = setup
    queries, _ = publish_round(db, archive, n=3)
    app = make_app(db, archive)
    for i in range(6):
        bot = TestClient(app, base_url="http://localhost")
        shown = bot.get("/api/next", params={"annotator": f"bot{i}"}).json()["query"]
        assert answer(bot, shown["id"], annotator=f"bot{i}").status_code == 200
        assert bot.post("/api/undo", json={"annotator": f"bot{i}"}).status_code == 200
    assert_a_real_labeller_gets_every_query(app, queries)


@pytest.mark.parametrize(
    "name, route",
    [
        *((n, r) for n in ("\ud800", "a\udfffb") for r in ("/api/answer", "/api/undo")),
        # a URL carries UTF-8 only: in /api/next the control characters
        *(
            (n, r)
            for n in ("tab\there", "nul\x00")
            for r in ("/api/answer", "/api/undo", "/api/next")
        ),
    ],
)
def test_names_that_cannot_be_stored_are_400_with_the_headers(setup, name, route):
    """Measured before: a lone surrogate gave SQLite's UnicodeEncodeError, a 500 without them."""
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=1)
    if route == "/api/next":
        reply = client.get(route, params={"annotator": name})
    else:  # valid JSON: json.dumps escapes the surrogate as \ud800
        body = json.dumps({"query_id": queries[0].id, "choice": "left", "annotator": name})
        reply = client.post(route, content=body, headers={"Content-Type": "application/json"})
    assert reply.status_code == 400 and "annotator" in reply.json()["error"]
    assert reply.headers["X-Content-Type-Options"] == "nosniff"
    assert "default-src 'none'" in reply.headers["Content-Security-Policy"]
    assert db.round_labels(0)[0] == []


def test_a_fault_of_the_server_is_a_500_with_the_headers(setup, monkeypatch):
    db, archive, client = setup
    publish_round(db, archive, n=1)

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(db, "next_query", broken)
    reply = client.get("/api/next", params={"annotator": "ada"})
    assert reply.status_code == 500 and "not saved" in reply.json()["error"]
    assert reply.headers["X-Content-Type-Options"] == "nosniff"
    assert reply.headers["Cache-Control"] == "no-store"


def test_a_labeller_who_answered_keeps_the_query_they_are_shown(setup):
    db, archive, _ = setup
    publish_round(db, archive, n=2)
    app = make_app(db, archive)
    ada, bob = (TestClient(app, base_url="http://localhost") for _ in range(2))
    first = ada.get("/api/next", params={"annotator": "ada"}).json()["query"]
    assert answer(ada, first["id"]).status_code == 200
    shown = ada.get("/api/next", params={"annotator": "ada"}).json()["query"]
    assert bob.get("/api/next", params={"annotator": "bob"}).json()["query"] is None
    assert answer(ada, shown["id"]).status_code == 200


@pytest.mark.parametrize("query_id", [2**63, 10**30, -1, -(2**70)])
def test_huge_or_negative_ids_are_4xx_not_500(setup, query_id):
    """Measured before: OverflowError, a 500."""
    db, archive, client = setup
    publish_round(db, archive, n=1)
    reply = answer(client, query_id)
    assert reply.status_code == 404 and "unknown query" in reply.json()["error"]
    assert client.get(f"/clips/{abs(query_id)}").status_code == 404


def test_deeply_nested_json_is_a_400(setup):
    """Measured before: RecursionError, a 500."""
    _, _, client = setup
    body = b"[" * 2000 + b"]" * 2000
    reply = client.post("/api/answer", content=body, headers={"Content-Type": "application/json"})
    assert reply.status_code == 400 and "nested" in reply.json()["error"]


def test_every_reply_carries_nosniff_and_a_restrictive_csp(setup):
    db, archive, client = setup
    publish_round(db, archive, n=1)
    page = client.get("/")
    for reply in (page, client.get("/api/next?annotator=ada"), client.get("/clips/999")):
        assert reply.headers["X-Content-Type-Options"] == "nosniff"
        assert reply.headers["X-Frame-Options"] == "DENY"
        assert reply.headers["Referrer-Policy"] == "no-referrer"
    csp = dict(
        part.strip().split(" ", 1) for part in page.headers["Content-Security-Policy"].split(";")
    )
    assert csp["default-src"] == "'none'" and csp["frame-ancestors"] == "'none'"
    assert "unsafe-inline" not in page.headers["Content-Security-Policy"]
    script = page.text.split("<script>")[1].split("</script>")[0]
    digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
    assert csp["script-src"] == f"'sha256-{digest}'"  # the page's own script, nothing else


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


# ------------------------------------------- issue 38: numbers, the database, slow clients


def raw_answer(client, query_id, shown_at: str):
    """An answer whose ``shown_at`` is the JSON text ``shown_at`` (NaN and Infinity
    included: Python's JSON reads them)."""
    body = f'{{"query_id": {query_id}, "choice": "left", "annotator": "ada", "shown_at": '
    body += f"{shown_at}}}"
    return client.post("/api/answer", content=body, headers={"Content-Type": "application/json"})


@pytest.mark.parametrize(
    "shown_at",
    ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "100000000000000000000", "-1", "1e11",
     "true", "[1]", '"1"'],
)  # fmt: skip
def test_non_finite_or_out_of_range_times_are_400_naming_the_field(setup, shown_at):
    """Measured before: NaN, +-Infinity and 1e400 were saved (the JSONL export then carried
    Infinity), ``true`` was saved as 1.0 and 10**20 was a 500 (SQLite's OverflowError)."""
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=1)
    reply = raw_answer(client, queries[0].id, shown_at)
    assert reply.status_code == 400, reply.text
    assert "shown_at must be a finite number of seconds" in reply.json()["error"]
    assert reply.headers["X-Content-Type-Options"] == "nosniff"
    assert db.round_labels(0) == {0: []} and db.export("jsonl") == ""
    assert raw_answer(client, queries[0].id, "1700000000.25").status_code == 200


def strict_json(line: str):
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON (RFC 8259)")

    return json.loads(line, parse_constant=refuse)


def test_exports_are_strict_json_even_of_times_an_older_version_stored(setup):
    db, archive, client = setup
    queries, _ = publish_round(db, archive, n=2)
    assert answer(client, queries[0].id, shown_at=5.0).status_code == 200
    assert answer(client, queries[1].id, annotator="bob", shown_at=6.0).status_code == 200
    raw = sqlite3.connect(db.path)  # what the server stored before it checked times
    with raw:
        raw.execute("UPDATE answers SET shown_at = 1e999 WHERE query_id = ?", (queries[0].id,))
    raw.close()
    lines = client.get("/api/export", params={"format": "jsonl"}).text.splitlines()
    assert [strict_json(line)["shown_at"] for line in lines] == [None, 6.0]
    rows = client.get("/api/export", params={"format": "csv"}).text.splitlines()
    assert "inf" not in rows[1].lower() and rows[2].split(",")[9] == "6.0"
    with pytest.raises(AnswerError, match="shown_at must be a finite number"):
        db.answer(queries[1].id, "cy", "left", shown_at=float("inf"))  # Python callers too


def test_an_emptied_database_beside_published_rounds_is_refused(tmp_path):
    """Measured before: labels.sqlite truncated to 0 bytes opened as a new database, and the
    next publish overwrote round_00000.pt (its answers would be asked for again)."""
    from tests.teachers.test_human import make_pairs
    from torchrl_pref import HumanTeacher
    from torchrl_pref.data.integrity import IntegrityError

    root = tmp_path / "human"
    teacher = HumanTeacher(root, serve=False)
    teacher.publish(make_pairs())
    teacher.close()
    frames = (root / "queries" / "round_00000.pt").read_bytes()
    (root / "labels.sqlite").write_bytes(b"")
    with pytest.raises(IntegrityError, match=r"labels\.sqlite is missing or empty but"):
        HumanTeacher(root, serve=False)
    assert (root / "labels.sqlite").stat().st_size == 0  # left as it was found
    assert (root / "queries" / "round_00000.pt").read_bytes() == frames
    serve = [sys.executable, "-m", "torchrl_pref.labelling", "serve", str(root), "--port", "0"]
    done = subprocess.run(serve, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "labels.sqlite does not exist or is empty" in done.stderr


def test_a_database_older_than_its_rounds_is_refused_before_any_overwrite(tmp_path):
    """An older copy of labels.sqlite restored (one round published, the rounds after it on
    disk): its next publish would overwrite round_00001.pt. A round saved but never
    published (the run killed in between) is still written again."""
    from tests.teachers.test_human import make_pairs
    from torchrl_pref import HumanTeacher
    from torchrl_pref.data.integrity import IntegrityError

    root = tmp_path / "human"
    teacher = HumanTeacher(root, serve=False)
    teacher.publish(make_pairs())
    teacher.close()
    old = (root / "labels.sqlite").read_bytes()
    teacher = HumanTeacher(root, serve=False)
    teacher.publish(make_pairs())
    teacher.publish(make_pairs())
    teacher.close()
    frames = {p.name: p.read_bytes() for p in (root / "queries").glob("round_*.pt")}
    (root / "labels.sqlite").write_bytes(old)
    with pytest.raises(IntegrityError, match=r"labels\.sqlite has published 1 round.*round_00002"):
        HumanTeacher(root, serve=False)
    assert {p.name: p.read_bytes() for p in (root / "queries").glob("round_*.pt")} == frames
    # a round saved, never published: written again by the next publish
    (root / "queries" / "round_00001.pt").unlink()
    (root / "queries" / "round_00002.pt").unlink()
    (root / "queries" / "round_00002.json").unlink()
    teacher = HumanTeacher(root, serve=False)
    assert teacher.publish(make_pairs()) == 1
    teacher.close()


def test_a_newer_format_database_is_refused_without_a_byte_written(tmp_path):
    """Measured before: the refused file had been switched to WAL mode first (its header
    rewritten, -wal and -shm files made beside it)."""
    from torchrl_pref.data.integrity import IntegrityError

    path = tmp_path / "labels.sqlite"
    LabelDB(path).close()
    raw = sqlite3.connect(path)
    raw.execute("PRAGMA journal_mode=DELETE")
    raw.execute("PRAGMA user_version=99")
    raw.close()
    before, listing = path.read_bytes(), sorted(os.listdir(tmp_path))
    with pytest.raises(IntegrityError, match="label database of format 99"):
        LabelDB(path)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == listing
    raw = sqlite3.connect(path)
    assert raw.execute("PRAGMA journal_mode").fetchone() == ("delete",)
    raw.close()


HALF_REQUEST = b"GET /api/next?annotator=x HTTP/1.1\r\nHost: localhost\r\n"  # no blank line


def half_sent(port: int, data: bytes = HALF_REQUEST) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(data)
    return sock


def closed_after(sock: socket.socket, opened: float, deadline: float) -> float | None:
    """Seconds from ``opened`` until the server closed ``sock`` (None: still open at
    ``deadline``, a ``time.monotonic()``); what it sent first (a 408) is read and dropped."""
    try:
        while time.monotonic() < deadline:
            sock.settimeout(max(0.01, deadline - time.monotonic()))
            if not sock.recv(4096):
                return time.monotonic() - opened
    except (TimeoutError, BlockingIOError):
        return None
    except ConnectionResetError:
        return time.monotonic() - opened
    finally:
        sock.close()
    return None


def test_half_sent_requests_are_dropped_within_the_read_timeout(tmp_path):
    """Measured before: a connection that sent half a request was held for ever (uvicorn has
    no read timeout; its keep-alive timer starts after a first answer), one that sent a
    byte every 0.1 s too."""
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    publish_round(db, archive, n=1)
    server = LabelServer(db, archive, port=0, token="", read_timeout_s=1.0).start()
    try:
        opened = time.monotonic()
        halves = [half_sent(server.port) for _ in range(20)]
        dribbler = half_sent(server.port, b"G")

        def dribble():
            for byte in b"ET / HTTP/1.1\r\nHost: localhost\r\n":
                time.sleep(0.1)
                try:
                    dribbler.send(bytes([byte]))
                except OSError:
                    return

        threading.Thread(target=dribble, daemon=True).start()
        with httpx2.Client(base_url=f"http://127.0.0.1:{server.port}", timeout=10) as client:
            started = time.monotonic()
            assert client.get("/api/next", params={"annotator": "ada"}).status_code == 200
            assert time.monotonic() - started < 0.5  # served at once beside them
            first = half_sent(server.port, b"GET / HTTP/1.1\r\nHost: localhost\r\n")
            assert first.recv(12) in (b"", b"HTTP/1.1 408")  # a 408, then closed
            first.close()
        closed = [closed_after(s, opened, deadline=opened + 4.0) for s in [*halves, dribbler]]
        assert all(c is not None and c < 1.0 + 2.0 for c in closed), closed
    finally:
        server.stop()


def test_a_flood_of_half_sent_requests_cannot_lock_a_labeller_out(tmp_path):
    """The page's server run as a person runs it, at ``ulimit -n 256``, and 400 connections
    that each sent half a request. Measured before: past ~250 the server could accept no
    connection (EMFILE) and a labeller's request was never answered."""
    db = LabelDB(tmp_path / "human" / "labels.sqlite")
    publish_round(db, QueryArchive(tmp_path / "human" / "queries"), n=1)
    db.close()

    def low_limit():  # ulimit -n 256 in the server's process
        _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))

    cmd = [sys.executable, "-m", "torchrl_pref.labelling", "serve", str(tmp_path / "human")]
    cmd += ["--port", "0", "--token", ""]
    server = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, preexec_fn=low_limit
    )
    try:
        line = server.stdout.readline()
        assert line.startswith("labelling page: "), line
        port = int(line.split()[2].rsplit(":", 1)[1].strip("/"))
        flood = [half_sent(port) for _ in range(400)]
        with httpx2.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
            started = time.monotonic()
            reply = client.get("/api/next", params={"annotator": "ada"})
            assert reply.status_code == 200 and reply.json()["query"] is not None
            assert time.monotonic() - started < 3.0
        for sock in flood:
            sock.close()
        assert server.poll() is None  # still serving
    finally:
        server.kill()
        server.wait(10)


def test_a_clip_being_rendered_blocks_no_other_request(tmp_path, monkeypatch):
    """Measured before: a clip rendered on the server's event loop (~1.6 s for a real one)
    and every other request waited for it."""
    import torchrl_pref.labelling.clips as clips

    real, rendering = clips.write_query_clip, threading.Event()

    def slow_render(*args, **kwargs):
        rendering.set()
        time.sleep(2.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(clips, "write_query_clip", slow_render)
    db, archive = LabelDB(tmp_path / "l.sqlite"), QueryArchive(tmp_path / "q")
    queries, _ = publish_round(db, archive, n=1)
    server = LabelServer(db, archive, port=0, token="").start()
    base, got = f"http://127.0.0.1:{server.port}", {}

    def fetch_clip():
        with httpx2.Client(timeout=30) as client:
            got["clip"] = client.get(f"{base}/clips/{queries[0].id}")

    try:
        fetching = threading.Thread(target=fetch_clip)
        fetching.start()
        assert rendering.wait(10)
        started = time.monotonic()
        with httpx2.Client(base_url=base, timeout=30) as client:
            assert client.get("/api/next", params={"annotator": "ada"}).status_code == 200
            assert client.get("/").status_code == 200
        waited = time.monotonic() - started
        fetching.join(30)
        assert waited < 1.0, f"{waited:.2f} s behind the clip being rendered"
        assert got["clip"].status_code == 200 and got["clip"].content[4:8] == b"ftyp"
    finally:
        server.stop()


def test_the_archive_s_temporary_files_are_never_written_through_a_link(tmp_path):
    """A round's pairs and digest go to temporary files created by the archive. Measured
    before: links planted at ``round_00000.tmp`` and ``round_00000.json.tmp`` took the
    pairs and the digest outside, and became the archive's files."""
    from torchrl_pref.data.integrity import IntegrityError

    outside = tmp_path / "outside"
    outside.mkdir()
    archive = QueryArchive(tmp_path / "queries")
    pixels = torch.zeros(2, 2, 3, 1, 16, 16, dtype=torch.uint8)
    pairs = TensorDict({("segments", "pixels"): pixels}, [2])
    for name in ("round_00000.tmp", "round_00000.json.tmp"):
        link = tmp_path / "queries" / name
        link.symlink_to(outside / name)
        with pytest.raises(IntegrityError, match=rf"{name} is a symbolic link"):
            archive.save_round(0, pairs)
        assert list(outside.iterdir()) == []
        link.unlink()
    archive.save_round(0, pairs)
    saved = QueryArchive(tmp_path / "queries").load_round(0)
    assert torch.equal(saved["segments", "pixels"], pixels)
