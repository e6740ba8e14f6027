"""HumanTeacher: rounds published to the page, answers over HTTP, persistence across kills."""

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import httpx2
import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import HumanTeacher, PreferenceBuffer


def make_pairs(n=3, steps=4):
    segments = TensorDict(
        {
            "pixels": torch.randint(0, 255, (n, 2, steps, 1, 16, 16), dtype=torch.uint8),
            "step_id": torch.arange(n * 2 * steps).reshape(n, 2, steps),
            "true_reward": torch.rand(n, 2, steps),
        },
        [n, 2, steps],
    )
    return TensorDict(segments=segments, batch_size=[n])


def page_client(url: str) -> httpx2.Client:
    """A client of the page's API at the printed URL (its token passed on as the page does)."""
    parts = urllib.parse.urlsplit(url)
    token = urllib.parse.parse_qs(parts.query).get("token", [""])[0]
    headers = {"X-Label-Token": token} if token else {}
    return httpx2.Client(base_url=f"{parts.scheme}://{parts.netloc}", headers=headers, timeout=10)


def answer_over_http(url, choices, annotator="ada"):
    """A labeller: waits for each query, answers it through the page's API."""
    with page_client(url) as client:
        for choice in choices:
            while (
                q := client.get("/api/next", params={"annotator": annotator}).json()["query"]
            ) is None:
                time.sleep(0.02)
            assert client.get(q["clip"]).status_code == 200  # the page loads the clip first
            reply = client.post(
                "/api/answer", json={"query_id": q["id"], "choice": choice, "annotator": annotator}
            )
            assert reply.json()["saved"], reply.text


@pytest.fixture
def teacher(tmp_path):
    teacher = HumanTeacher(tmp_path / "human", timeout_s=20, port=0, poll_s=0.02)
    yield teacher
    teacher.close()


def test_a_round_answered_in_the_page(teacher, caplog):
    caplog.set_level(logging.INFO, logger="torchrl_pref")
    person = threading.Thread(
        target=answer_over_http, args=(teacher.url, ["right", "equal", "left"])
    )
    person.start()
    labels, mask = teacher.label(make_pairs(3))
    person.join()
    assert labels.tolist() == [1.0, 0.5, 0.0] and mask.all()
    assert teacher.counts.as_dict() == {"asked": 3, "labelled": 3, "equal": 1, "skipped": 0}
    assert teacher.url in caplog.text  # the URL is logged for the person


def test_skip_and_timeout_go_on_with_what_was_answered(tmp_path, caplog):
    teacher = HumanTeacher(tmp_path, timeout_s=1.0, serve=False, poll_s=0.02)
    round_pairs = make_pairs(3)

    def person():
        while (q := teacher.db.next_query("ada")) is None:
            time.sleep(0.01)
        teacher.db.answer(q.id, "ada", "skip")
        teacher.db.answer(teacher.db.next_query("ada").id, "ada", "left")

    threading.Thread(target=person).start()
    start = time.monotonic()
    labels, mask = teacher.label(round_pairs)
    assert 1.0 <= time.monotonic() - start < 5
    assert mask.tolist() == [False, True, False] and labels[1] == 0.0
    assert "timed out" in caplog.text
    assert teacher.counts.as_dict() == {"asked": 3, "labelled": 1, "equal": 0, "skipped": 2}
    late = teacher.db.next_query("ada")
    assert late is None  # the round is closed: its last query is no longer shown
    teacher.close()


def test_several_answers_per_query_are_averaged(tmp_path):
    teacher = HumanTeacher(tmp_path, timeout_s=20, serve=False, poll_s=0.02, answers_per_query=2)

    def people():
        for who, choice in (("ada", "right"), ("bob", "left")):
            while (q := teacher.db.next_query(who)) is None:
                time.sleep(0.01)
            teacher.db.answer(q.id, who, choice)

    threading.Thread(target=people).start()
    labels, mask = teacher.label(make_pairs(1))
    assert labels.tolist() == [0.5] and mask.all()
    teacher.close()


def test_answers_are_linked_to_the_preference_buffer(teacher, tmp_path):
    threading.Thread(target=answer_over_http, args=(teacher.url, ["right", "skip"])).start()
    pairs = make_pairs(2)
    labels, mask = teacher.label(pairs)
    pairs["label"] = labels
    buffer = PreferenceBuffer(tmp_path / "prefs", capacity=10)
    teacher.committed(buffer.extend(pairs[mask]))
    exported = teacher.db.export("csv").splitlines()
    assert exported[1].endswith(",0") and exported[2].endswith(",")  # slot 0; skip: none
    assert teacher.recover() is None  # nothing answered is missing from the buffer


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_page(root, port, console_script=False):
    """The page as a process: ``python -m torchrl_pref.labelling`` or the installed
    ``torchrl-pref-label`` console script."""
    command = (
        [str(Path(sys.executable).with_name("torchrl-pref-label"))]
        if console_script
        else [sys.executable, "-m", "torchrl_pref.labelling"]
    )
    proc = subprocess.Popen(
        [*command, "serve", str(root), "--port", str(port)],
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert "labelling page" in line, line
    return proc, line.split()[2]


def test_killing_the_page_server_between_answers_loses_nothing(tmp_path):
    teacher = HumanTeacher(tmp_path / "human", serve=False)
    pairs = make_pairs(3)
    round_index = teacher.publish(pairs)
    port = free_port()
    server, url = start_page(tmp_path / "human", port)
    try:
        answer_over_http(url, ["right"])
        server.send_signal(signal.SIGKILL)  # no shutdown, no flush
        server.wait()
        server, url = start_page(tmp_path / "human", port, console_script=True)
        with page_client(url) as client:
            pending = client.get("/api/next", params={"annotator": "bob"}).json()
        assert pending["query"]["position"] == 1  # the unanswered ones are still shown
        answer_over_http(url, ["left", "equal"], annotator="bob")
    finally:
        server.send_signal(signal.SIGKILL)
        server.wait()
    recovered = teacher.recover()  # the recipe does this when it resumes
    assert recovered["label"].tolist() == [1.0, 0.0, 0.5]
    assert torch.equal(recovered["segments", "pixels"], pairs["segments", "pixels"])
    buffer = PreferenceBuffer(tmp_path / "prefs", capacity=10)
    teacher.committed(buffer.extend(recovered))
    assert len(buffer) == 3 and buffer[:]["label"].tolist() == [1.0, 0.0, 0.5]
    assert teacher.recover() is None
    assert round_index == 0
    teacher.close()


def test_killing_the_labelling_run_mid_round_keeps_the_answers(tmp_path):
    script = f"""
import sys, torch
sys.path.insert(0, {os.path.dirname(__file__)!r})
from test_human import make_pairs
from torchrl_pref import HumanTeacher
teacher = HumanTeacher({str(tmp_path / "human")!r}, port=0, timeout_s=600)
print(teacher.url, flush=True)
teacher.label(make_pairs(3))
"""
    run = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    url = run.stdout.readline().strip()
    answer_over_http(url, ["left", "right"])
    run.send_signal(signal.SIGKILL)
    run.wait()
    resumed = HumanTeacher(tmp_path / "human", serve=False)
    assert resumed.recover()["label"].tolist() == [0.0, 1.0]
    resumed.close()


def test_pairs_without_pixels_are_refused(tmp_path):
    teacher = HumanTeacher(tmp_path, serve=False)
    with pytest.raises(KeyError, match="pixels"):
        teacher.label(TensorDict({("segments", "true_reward"): torch.zeros(1, 2, 3)}, [1]))
    teacher.close()


def resumed_store_pairs(n=3, steps=4):
    """Pairs as a resumed run's trajectory store gives them: its checkpoint restores the
    entries in sorted key order, so the nested ``("next", "done")`` comes first."""
    pairs = make_pairs(n, steps)
    segments = pairs["segments"]
    nested = TensorDict(
        {("next", "done"): torch.zeros(n, 2, steps, 1, dtype=torch.bool)}, [n, 2, steps]
    )
    for key in ("pixels", "step_id", "true_reward"):
        nested[key] = segments[key]
    assert next(iter(nested.keys())) == "next"
    return TensorDict(segments=nested, batch_size=[n])


def test_a_round_published_by_a_resumed_run_reads_back_and_is_shown(teacher):
    """Measured before: the round's file read back as AttributeError ('dict' object has no
    attribute 'shape'), raised as an IntegrityError: the page answered 500 for its clips
    and the next recover() raised."""
    pairs = resumed_store_pairs()
    teacher.publish(pairs)
    with page_client(teacher.url) as client:
        query = client.get("/api/next", params={"annotator": "ada"}).json()["query"]
        assert client.get(query["clip"]).status_code == 200
    from torchrl_pref.labelling.clips import QueryArchive

    again = QueryArchive(teacher.archive.root).load_round(0)  # from the file, not a cache
    assert again["segments"].batch_size == (3, 2, 4)
    for key in pairs.keys(True, True):
        assert torch.equal(again[key], pairs[key]), key
    teacher.db.answer(query["id"], "ada", "right")
    assert teacher.recover()["label"].tolist() == [1.0]


@pytest.mark.parametrize("resumed", [False, True])
def test_rounds_saved_in_the_older_format_still_read_back(tmp_path, resumed):
    """Format 1 (``to_dict()``), written by earlier versions, a resumed run's included."""
    from torchrl_pref.labelling.clips import QueryArchive

    pairs = (resumed_store_pairs if resumed else make_pairs)()
    archive = QueryArchive(tmp_path / "queries")
    torch.save(pairs.select("segments").to_dict(), archive.root / "round_00000.pt")
    with pytest.warns(UserWarning, match="no digest"):  # an older version's: trusted once
        again = archive.load_round(0)
    assert again["segments"].batch_size == (3, 2, 4)
    for key in pairs.keys(True, True):
        assert torch.equal(again[key], pairs[key]), key
