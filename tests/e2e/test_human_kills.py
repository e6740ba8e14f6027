"""SIGKILL battery of the recipe with the human teacher: a person's answers survive any kill.

The recipe runs with ``teacher=human``; a labeller thread answers every query the page shows
through its HTTP API (the clip fetched first, as the page does), at random. The run is
SIGKILLed at random moments (a random time after its page is up, or right after a random
answer was saved) and resumed each time until it finishes. Then:

* no answer lost: every answer the page said was saved is in the label database, and every
  answered query's label is in the preference buffer exactly once (at the slot the database
  links it to, nothing else in the buffer, nothing evicted);
* no pair asked twice: the published pairs are all different, byte for byte;
* the run finished (summary, reward model) and resumes again; the summary's counts are the
  database's and the buffer's.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import httpx2
import pytest
import yaml

from tests.recipes.test_pebble_aug import REPO, TINY
from torchrl_pref import PreferenceBuffer
from torchrl_pref.data.integrity import pair_checksums
from torchrl_pref.labelling import LabelDB, QueryArchive

CHOICES = ["left", "right", "equal", "skip"]
URL = re.compile(r"labelling page: (http://\S+)")


class Labeller(threading.Thread):
    """A person at the page: answers each query shown, at random, until told to stop.

    ``saved`` gets every query id the page said it saved, with the choice; ``clip_errors``
    every clip the page could not serve. After ``kill_after`` saved answers it kills the run
    (its session), right after the reply: the run is then inside a round's wait.
    """

    def __init__(self, url: str, rng: random.Random, saved: dict, pid: int, kill_after=None):
        super().__init__(daemon=True)
        parts = urllib.parse.urlsplit(url)
        token = urllib.parse.parse_qs(parts.query).get("token", [""])[0]
        self.base = f"{parts.scheme}://{parts.netloc}"
        self.headers = {"X-Label-Token": token} if token else {}
        self.rng, self.saved, self.pid, self.kill_after = rng, saved, pid, kill_after
        self.clip_errors: list[str] = []
        self.answers = 0
        self.stop = threading.Event()

    def run(self) -> None:
        with httpx2.Client(base_url=self.base, headers=self.headers, timeout=10) as client:
            while not self.stop.is_set():
                try:
                    self.answer_one(client)
                except (httpx2.HTTPError, ValueError):  # the run was killed or has ended
                    self.stop.wait(0.1)

    def answer_one(self, client) -> None:
        query = client.get("/api/next", params={"annotator": "ada"}).json()["query"]
        if query is None:
            self.stop.wait(0.05)
            return
        clip = client.get(query["clip"])
        if clip.status_code != 200:
            self.clip_errors.append(f"{query['clip']}: {clip.status_code} {clip.text[:200]}")
            return
        self.stop.wait(self.rng.uniform(0, 0.05))
        choice = self.rng.choice(CHOICES)
        body = {"query_id": query["id"], "choice": choice, "annotator": "ada"}
        reply = client.post("/api/answer", json=body)
        if reply.status_code == 200 and reply.json().get("saved"):
            self.saved[query["id"]] = choice
            self.answers += 1
            if self.answers == self.kill_after:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.pid, signal.SIGKILL)


@dataclass
class Trial:
    """What one trial did and found."""

    kills: int = 0
    starts: int = 0
    saved: dict = field(default_factory=dict)
    published: int = 0
    answered: int = 0
    lost: int = 0
    duplicates: int = 0
    asked_twice: int = 0
    seconds: float = 0.0


def start_run(tmp_path: Path, run_dir: Path, overrides: list[str], resume: bool):
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, *overrides]
    cmd += [f"resume={run_dir}" if resume else f"run_dir={run_dir}"]
    cmd += [f"hydra.run.dir={tmp_path / 'hydra'}"]
    out = tmp_path / f"stdout{time.monotonic_ns()}.txt"
    with open(out, "w") as f:
        proc = subprocess.Popen(
            cmd, cwd=tmp_path, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
        )
    return proc, out


def wait_for_url(proc, out: Path, timeout: float = 300) -> str | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = URL.search(out.read_text())
        if found:
            return found.group(1)
        if proc.poll() is not None:
            return None
        time.sleep(0.05)
    raise AssertionError(f"no labelling page in {timeout} s:\n{out.read_text()[-3000:]}")


def published_queries(db: LabelDB) -> int:
    return sum(len(db.round_labels(r)) for r in range(db.next_round()))


def run_until_finished(tmp_path: Path, seed: int, overrides: list[str], kills: list) -> Trial:
    """Runs, kills (one per entry of ``kills``: ``("answer", n)`` after the n-th saved answer,
    ``("time", s)`` s seconds after the page is up) and resumes until the run finishes."""
    rng = random.Random(seed)
    run_dir = tmp_path / f"run{seed}"
    trial, started = Trial(), time.monotonic()
    resume = False
    while True:
        proc, out = start_run(tmp_path, run_dir, overrides, resume)
        trial.starts += 1
        labeller = None
        try:
            kill = kills[trial.kills] if trial.kills < len(kills) else None
            url = wait_for_url(proc, out)
            if url is not None:
                after = kill[1] if kill and kill[0] == "answer" else None
                labeller = Labeller(url, rng, trial.saved, proc.pid, kill_after=after)
                labeller.start()
            if kill and kill[0] == "time":
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=kill[1])
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=300)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            if labeller is not None:
                labeller.stop.set()
                labeller.join(timeout=30)
        if labeller is not None:
            assert not labeller.clip_errors, labeller.clip_errors  # every clip shown
        if proc.returncode == 0:
            break
        assert proc.returncode == -signal.SIGKILL, out.read_text()[-3000:]
        trial.kills += 1
        resume = (run_dir / "checkpoint" / "state.pt").exists() or (
            run_dir / "checkpoint.old" / "state.pt"
        ).exists()
        if not resume and run_dir.exists():  # killed before its first checkpoint
            database = run_dir / "human" / "labels.sqlite"
            if database.exists():
                db = LabelDB(database)
                assert published_queries(db) == 0  # nothing asked before it: nothing lost
                db.close()
            shutil.rmtree(run_dir)
        assert trial.starts < 20, "the run never finished"
    trial.seconds = time.monotonic() - started
    check_run(tmp_path, run_dir, overrides, trial)
    return trial


def check_run(tmp_path: Path, run_dir: Path, overrides: list[str], trial: Trial) -> None:
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["final_eval_return"] is not None and summary["frames"] == 400
    assert (run_dir / "reward_model" / "config.json").exists()
    db = LabelDB(run_dir / "human" / "labels.sqlite")
    try:
        rows = [json.loads(line) for line in db.export("jsonl").splitlines()]
        live = [r for r in rows if r["undone_at"] is None]
        trial.published = published_queries(db)
        archive = QueryArchive(run_dir / "human" / "queries")
        ids = []
        for round_index in range(db.next_round()):
            ids += pair_checksums(archive.load_round(round_index).select("segments"))
    finally:
        db.close()
    # every answer the page saved is in the database, as given
    given = {r["query_id"]: r["choice"] for r in live}
    assert {q: given.get(q) for q in trial.saved} == trial.saved
    answered = {r["query_id"]: r for r in live if r["choice"] != "skip"}
    trial.answered = len(answered)
    slots = [r["buffer_slot"] for r in answered.values()]
    trial.lost = sum(slot is None for slot in slots)
    trial.duplicates = len(slots) - len(set(slots))
    trial.asked_twice = len(ids) - len(set(ids))
    buffer = PreferenceBuffer(run_dir / "preferences")
    state, labels = buffer.state(), buffer.entry("label").tolist()
    label_of = {"left": 0.0, "right": 1.0, "equal": 0.5}
    assert trial.lost == 0 and trial.duplicates == 0 and trial.asked_twice == 0, trial
    assert state["start"] == 0 and state["end"] == len(answered)  # nothing else, none evicted
    assert sorted(slots) == list(range(len(answered)))
    for r in answered.values():
        assert labels[r["buffer_slot"]] == label_of[r["choice"]], r
    assert summary["asked"] == trial.published <= 16
    assert summary["labels"] == state["end"] == len(answered)
    assert summary["equal_labels"] == labels.count(0.5)
    # resumable once more: nothing to collect, nothing asked, the same counts
    proc, out = start_run(tmp_path, run_dir, overrides, resume=True)
    assert proc.wait(timeout=300) == 0, out.read_text()[-3000:]
    assert PreferenceBuffer(run_dir / "preferences").state() == state
    again = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert (again["asked"], again["labels"]) == (summary["asked"], summary["labels"])


OVERRIDES = [
    "teacher=human",
    "teacher.port=0",
    "teacher.timeout_s=60",
    "checkpoint.interval=100",
]


def test_a_person_s_answers_survive_kills_mid_round(tmp_path):
    """Two kills inside the rounds' waits (after the 3rd answer, then the resumed run's 6th),
    a resume after each."""
    trial = run_until_finished(tmp_path, 0, OVERRIDES, kills=[("answer", 3), ("answer", 6)])
    assert trial.kills == 2 and trial.answered > 0
    print(trial)


@pytest.mark.slow  # ~20 min on 2 busy cores: ten trials of 1-3 kills each, at random moments
@pytest.mark.timeout(3600)
def test_a_person_s_answers_survive_random_kills(tmp_path):
    trials = []
    for seed in range(10):
        rng = random.Random(1000 + seed)
        kills = [
            ("answer", rng.randint(1, 8)) if rng.random() < 0.5 else ("time", rng.uniform(0, 30))
            for _ in range(rng.randint(1, 3))
        ]
        trials.append(run_until_finished(tmp_path, seed, OVERRIDES, kills))
        print(f"trial {seed}: kills {kills}:", trials[-1], flush=True)
    totals = {
        "trials": len(trials),
        "kills": sum(t.kills for t in trials),
        "published": sum(t.published for t in trials),
        "answered": sum(t.answered for t in trials),
        "lost": sum(t.lost for t in trials),
        "duplicates": sum(t.duplicates for t in trials),
        "asked_twice": sum(t.asked_twice for t in trials),
        "seconds": round(sum(t.seconds for t in trials)),
    }
    print("battery:", totals)
    assert totals["lost"] == totals["duplicates"] == totals["asked_twice"] == 0
