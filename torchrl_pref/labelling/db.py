"""SQLite store of published queries and people's answers (WAL mode, one commit per answer)."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import sqlite3
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from torchrl_pref.data.formats import FORMAT_VERSIONS, check_format
from torchrl_pref.data.integrity import IntegrityError, exclusive_temp, refuse_symlinks

#: The answers a labeller can give and the label each one means (P[segment 1 preferred]).
CHOICES: dict[str, float | None] = {"left": 0.0, "right": 1.0, "equal": 0.5, "skip": None}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS queries (
    id INTEGER PRIMARY KEY,
    round INTEGER NOT NULL,
    position INTEGER NOT NULL,
    segment0 INTEGER,
    segment1 INTEGER,
    length INTEGER NOT NULL,
    answers_needed INTEGER NOT NULL,
    created_at REAL NOT NULL,
    closed INTEGER NOT NULL DEFAULT 0,
    buffer_slot INTEGER,
    UNIQUE (round, position)
);
CREATE TABLE IF NOT EXISTS answers (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id INTEGER NOT NULL REFERENCES queries (id),
    annotator TEXT NOT NULL,
    choice TEXT NOT NULL CHECK (choice IN ('left', 'right', 'equal', 'skip')),
    shown_at REAL,
    answered_at REAL NOT NULL,
    undone_at REAL,
    session TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS answers_by_query ON answers (query_id);
CREATE TABLE IF NOT EXISTS leases (
    query_id INTEGER NOT NULL REFERENCES queries (id),
    annotator TEXT NOT NULL,
    session TEXT NOT NULL DEFAULT '',
    expires REAL NOT NULL,
    PRIMARY KEY (query_id, annotator, session)
);
CREATE TABLE IF NOT EXISTS info (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class AnswerError(ValueError):
    """An answer the store refuses; ``status`` is the HTTP status that fits it."""

    def __init__(self, message: str, status: int = 409) -> None:
        super().__init__(message)
        self.status = status


#: Largest id SQLite stores (a signed 64-bit integer).
MAX_ID = 2**63 - 1


def check_annotator(name: object) -> str:
    """``name`` if it is a labeller's name SQLite can store; :class:`AnswerError` (400) if not.

    1 to 64 characters, valid Unicode (a lone surrogate such as ``"\\ud800"`` is valid
    JSON but not UTF-8), no control characters.

    Examples:
        >>> check_annotator("ada")
        'ada'
        >>> check_annotator("ada" + chr(0xD800))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.labelling.db.AnswerError: annotator must be valid Unicode text ...
    """
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise AnswerError("annotator must be a name of 1 to 64 characters.", 400)
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise AnswerError(
            "annotator must be valid Unicode text (no lone surrogates).", 400
        ) from None
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise AnswerError("annotator must not hold control characters.", 400)
    return name


#: Times accepted as ``shown_at`` (seconds since the epoch): finite, 1970 to 2286.
MAX_TIME_S = 1e10


def check_time(value: object, name: str = "shown_at") -> float | None:
    """``value`` as a float if it is a time SQLite and JSON can hold; :class:`AnswerError` (400).

    None (not given) passes; NaN, infinities (``1e400`` parses as one) and numbers outside
    ``0 .. MAX_TIME_S`` (``10**20`` overflows SQLite's integers) are refused, naming ``name``.

    Examples:
        >>> check_time(1700000000.5)
        1700000000.5
        >>> check_time(float("nan"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.labelling.db.AnswerError: shown_at must be a finite number ...
    """
    if value is None:
        return None
    if (
        not isinstance(value, int | float)
        or isinstance(value, bool)
        or not (isinstance(value, int) or math.isfinite(value))
        or not (0 <= value <= MAX_TIME_S)
    ):
        huge = isinstance(value, int) and value.bit_length() > 128  # repr: 4300 digits at most
        shown = "an integer of over 38 digits" if huge else repr(value)[:40]
        raise AnswerError(
            f"{name} must be a finite number of seconds since the epoch, from 0 to "
            f"{MAX_TIME_S:g}, got {shown[:40]}.",
            400,
        )
    return float(value)


def _finite(value):
    """A stored value fit for strict JSON and CSV: a non-finite float (only a database written
    before :func:`check_time` can hold one) is exported as missing."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def session_key(session: str | None) -> str:
    """What the database keeps of a browser session: a hash, never the cookie itself."""
    return hashlib.sha256(session.encode()).hexdigest()[:32] if session else ""


@dataclass(frozen=True)
class Query:
    """A published query, as the labelling page sees it."""

    id: int
    round: int
    position: int
    length: int


def spreadsheet_safe(value):
    """A text cell a spreadsheet would run as a formula, quoted (OWASP's CSV injection rule).

    Examples:
        >>> spreadsheet_safe("=HYPERLINK(1)"), spreadsheet_safe("ada"), spreadsheet_safe(-1)
        ("'=HYPERLINK(1)", 'ada', -1)
    """
    if isinstance(value, str) and value[:1] in ("=", "+", "-", "@", "\t", "\r"):
        return "'" + value
    return value


class LabelDB:
    """Queries shown to people and their answers, in one SQLite file.

    Every write is its own transaction in WAL mode with ``synchronous=FULL``: when
    :meth:`answer` returns, the answer is on disk, and a process killed at any moment
    leaves every returned answer in place. Answers are never deleted: an undo marks
    one ``undone_at``.

    A query is offered to one labeller at a time (a lease of ``lease_s`` seconds)
    until it holds ``answers_needed`` answers from different labellers.

    The page's calls carry a ``session`` (one per browser, issued by the server):
    a session holds at most one lease, can only undo its own answers, and its
    lease only keeps a query from others once the session has answered something
    (so made-up names or sessions that never answer cannot block a labeller).
    Calls without a session (Python, the CLI) lease and undo by annotator name.

    Args:
        path: the SQLite file (created with its tables if missing).
        lease_s: how long a shown query is kept for the labeller it was shown to.

    Examples:
        >>> import tempfile
        >>> db = LabelDB(tempfile.mkdtemp() + "/labels.sqlite")
        >>> [q.id for q in db.publish(round_index=0, segment_ids=[(0, 50), (10, 60)], length=5)]
        [0, 1]
        >>> db.next_query("ada").id
        0
        >>> db.answer(0, "ada", "right")
        1
        >>> db.round_labels(0)
        {0: [1.0], 1: []}
    """

    def __init__(self, path: str | Path, lease_s: float = 300.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.lease_s = lease_s
        self._lock = threading.Lock()
        if self.path.is_symlink():
            raise IntegrityError(f"{self.path} is a symbolic link: the answers stay in the run.")
        self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        try:
            # read only until the format is known to be ours: a newer version's file is
            # refused as it was found (journal_mode=WAL would rewrite its header)
            self._conn.execute("PRAGMA busy_timeout=10000")
            (check,) = self._conn.execute("PRAGMA quick_check").fetchone()
            if check != "ok":
                raise sqlite3.DatabaseError(check)
            (version,) = self._conn.execute("PRAGMA user_version").fetchone()
            check_format(self.path, "label database", version)
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            if version < FORMAT_VERSIONS["label database"]:
                self._migrate()
            self._conn.executescript(_SCHEMA)
            self._conn.execute(f"PRAGMA user_version={FORMAT_VERSIONS['label database']}")
        except sqlite3.Error as err:
            self._conn.close()
            raise IntegrityError(
                f"{self.path} is not a readable label database ({err}); it holds the answers "
                "given so far, so it is left as it is."
            ) from err
        except BaseException:  # a newer format's file (check_format): refused, closed
            self._conn.close()
            raise

    @staticmethod
    def is_new(path: str | Path) -> bool:
        """Whether ``path`` holds no label database yet: missing, empty (0 bytes, its WAL
        empty too) or a SQLite file without the ``queries`` table. Read only.

        Examples:
            >>> import tempfile
            >>> path = tempfile.mkdtemp() + "/labels.sqlite"
            >>> LabelDB.is_new(path), LabelDB.is_new(LabelDB(path).path)
            (True, False)
        """
        path = Path(path)
        if path.is_symlink():  # never opened through (SQLite would make its -wal there)
            return False
        if not path.is_file():
            return not path.exists()  # a directory or a link is no new database
        wal = path.with_name(path.name + "-wal")
        if path.stat().st_size == 0 and not (wal.is_file() and wal.stat().st_size > 0):
            return True
        try:
            conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
            try:
                rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
                return "queries" not in {row[0] for row in rows.fetchall()}
            finally:
                conn.close()
        except sqlite3.Error:  # unreadable: opening it says why
            return False

    def _migrate(self) -> None:
        """Format 0 (before sessions): add the column, recreate the (transient) leases,
        after a copy of the database as it was (``labels.sqlite.v0.bak``)."""
        tables = {row[0] for row in self._conn.execute("SELECT name FROM sqlite_master")}
        if "answers" in tables:
            # into a file created here (never through a link planted at the name), then renamed
            bak = refuse_symlinks(self.path.with_name(self.path.name + ".v0.bak"), self.path.parent)
            tmp = bak.with_name(bak.name + ".tmp")
            exclusive_temp(tmp).close()  # an empty file: SQLite's empty database
            backup = sqlite3.connect(tmp)
            try:
                with backup:
                    self._conn.backup(backup)
            finally:
                backup.close()
            os.replace(tmp, bak)
        if "answers" in tables:
            columns = {row[1] for row in self._conn.execute("PRAGMA table_info(answers)")}
            if "session" not in columns:
                self._conn.execute(
                    "ALTER TABLE answers ADD COLUMN session TEXT NOT NULL DEFAULT ''"
                )
        if "leases" in tables:
            columns = {row[1] for row in self._conn.execute("PRAGMA table_info(leases)")}
            if "session" not in columns:
                self._conn.execute("DROP TABLE leases")

    def close(self) -> None:
        self._conn.close()

    def _write(self, sql: str, params: Sequence = ()) -> sqlite3.Cursor:
        with self._lock:
            return self._conn.execute(sql, params)

    def _read(self, sql: str, params: Sequence = ()) -> list[tuple]:
        with self._lock:
            return self._conn.execute(sql, params).fetchall()

    # ------------------------------------------------------------------ publishing

    def next_round(self) -> int:
        (last,) = self._read("SELECT MAX(round) FROM queries")[0]
        return 0 if last is None else last + 1

    def publish(
        self,
        round_index: int,
        segment_ids: Sequence[tuple[int, int]],
        length: int,
        answers_needed: int = 1,
    ) -> list[Query]:
        """Publish a round of queries (one transaction); returns them with their ids."""
        if answers_needed < 1:
            raise ValueError(f"answers_needed must be >= 1, got {answers_needed}.")
        now = time.time()
        with self._lock:
            (first,) = self._conn.execute("SELECT COALESCE(MAX(id) + 1, 0) FROM queries").fetchone()
            rows = [
                (first + i, round_index, i, int(a), int(b), length, answers_needed, now)
                for i, (a, b) in enumerate(segment_ids)
            ]
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                self._conn.executemany(
                    "INSERT INTO queries (id, round, position, segment0, segment1, length, "
                    "answers_needed, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    rows,
                )
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        return [Query(r[0], r[1], r[2], r[5]) for r in rows]

    def close_round(self, round_index: int) -> None:
        """No more answers for this round (it was answered, or its time ran out)."""
        self._write("UPDATE queries SET closed = 1 WHERE round = ?", (round_index,))

    def query(self, query_id: int) -> Query | None:
        if not 0 <= query_id <= MAX_ID:
            return None
        rows = self._read(
            "SELECT id, round, position, length FROM queries WHERE id = ?", (query_id,)
        )
        return Query(*rows[0]) if rows else None

    # ------------------------------------------------------------------- answering

    # A lease is the requester's own, or another's that holds the query: unexpired and
    # from a caller without sessions or a session with an answer it has not undone (a
    # session that answers and undoes holds nothing from others).
    _MINE = (
        "(CASE WHEN :session = '' THEN l.session = '' AND l.annotator = :who "
        "ELSE l.session = :session END)"
    )
    _HOLDS = (
        "l.expires > :now AND NOT " + _MINE + " AND (l.session = '' OR EXISTS "
        "(SELECT 1 FROM answers s WHERE s.session = l.session AND s.undone_at IS NULL))"
    )
    _OPEN_FOR = (
        "SELECT q.id, q.round, q.position, q.length FROM queries q WHERE q.closed = 0 "
        "AND NOT EXISTS (SELECT 1 FROM answers a WHERE a.query_id = q.id "
        "AND a.annotator = :who AND a.undone_at IS NULL) "
        "AND (SELECT COUNT(*) FROM answers a WHERE a.query_id = q.id AND a.undone_at IS NULL) "
        "+ (SELECT COUNT(*) FROM leases l WHERE l.query_id = q.id AND " + _HOLDS + ") "
        "< q.answers_needed "
        # one already leased to this labeller first (a reload shows the same query; then
        # one leased to their name in another browser), then one nobody else is looking at
        "ORDER BY (SELECT COUNT(*) FROM leases l WHERE l.query_id = q.id AND l.expires > :now "
        "AND " + _MINE + ") DESC, (SELECT COUNT(*) FROM leases l WHERE l.query_id = q.id "
        "AND l.expires > :now AND l.annotator = :who) DESC, (SELECT COUNT(*) FROM leases l "
        "WHERE l.query_id = q.id AND l.expires > :now) ASC, q.id LIMIT 1"
    )

    def next_query(self, annotator: str, session: str | None = None) -> Query | None:
        """The query to show ``annotator`` next (leased to them), or None.

        Args:
            annotator: the labeller's name.
            session: the browser session asking (see the class); it then holds
                this lease and no other.
        """
        now, key = time.time(), session_key(session)
        with self._lock:
            row = self._conn.execute(
                self._OPEN_FOR, {"who": annotator, "now": now, "session": key}
            ).fetchone()
            if row is None:
                return None
            if key:
                self._conn.execute("DELETE FROM leases WHERE session = ?", (key,))
            self._conn.execute(
                "INSERT OR REPLACE INTO leases (query_id, annotator, session, expires) "
                "VALUES (?, ?, ?, ?)",
                (row[0], annotator, key, now + self.lease_s),
            )
        return Query(*row)

    def answer(
        self,
        query_id: int,
        annotator: str,
        choice: str,
        shown_at: float | None = None,
        session: str | None = None,
    ) -> int:
        """Commit an answer; returns its id once it is on disk.

        Raises:
            AnswerError: unknown query (404), invalid choice or ``shown_at`` (400,
                :func:`check_time`), a closed or
                already fully answered query, or a second answer by the same
                labeller (409).
        """
        if choice not in CHOICES:
            raise AnswerError(f"choice must be one of {sorted(CHOICES)}, got {choice!r}.", 400)
        check_annotator(annotator)
        shown_at = check_time(shown_at, "shown_at")
        if not 0 <= query_id <= MAX_ID:
            raise AnswerError(f"unknown query {query_id}.", 404)
        now, key = time.time(), session_key(session)
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                row = self._conn.execute(
                    "SELECT closed, answers_needed FROM queries WHERE id = ?", (query_id,)
                ).fetchone()
                if row is None:
                    raise AnswerError(f"unknown query {query_id}.", 404)
                if row[0]:
                    raise AnswerError(f"query {query_id} is closed: its round has ended.")
                mine, active = self._conn.execute(
                    "SELECT SUM(annotator = ?), COUNT(*) FROM answers "
                    "WHERE query_id = ? AND undone_at IS NULL",
                    (annotator, query_id),
                ).fetchone()
                if mine:
                    raise AnswerError(f"{annotator!r} already answered query {query_id}.")
                if active >= row[1]:
                    raise AnswerError(f"query {query_id} already has all its answers.")
                cursor = self._conn.execute(
                    "INSERT INTO answers (query_id, annotator, choice, shown_at, answered_at, "
                    "session) VALUES (?, ?, ?, ?, ?, ?)",
                    (query_id, annotator, choice, shown_at, now, key),
                )
                self._conn.execute(
                    "DELETE FROM leases WHERE query_id = ? AND annotator = ? AND session = ?",
                    (query_id, annotator, key),
                )
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        assert cursor.lastrowid is not None  # set by the INSERT above
        return cursor.lastrowid

    def undo(self, annotator: str, session: str | None = None) -> int:
        """Take back ``annotator``'s last answer to a query still open; returns the query id.

        With a ``session``, only an answer given in that session can be taken back.
        """
        check_annotator(annotator)
        now, key = time.time(), session_key(session)
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                row = self._conn.execute(
                    "SELECT a.id, a.query_id FROM answers a JOIN queries q ON q.id = a.query_id "
                    "WHERE a.annotator = ? AND a.undone_at IS NULL AND q.closed = 0 "
                    "AND (? = '' OR a.session = ?) ORDER BY a.id DESC LIMIT 1",
                    (annotator, key, key),
                ).fetchone()
                if row is None:
                    where = " in this browser session" if key else ""
                    raise AnswerError(
                        f"{annotator!r} has no answer to an open query to undo{where}."
                    )
                self._conn.execute("UPDATE answers SET undone_at = ? WHERE id = ?", (now, row[0]))
                if key:
                    self._conn.execute("DELETE FROM leases WHERE session = ?", (key,))
                self._conn.execute(
                    "INSERT OR REPLACE INTO leases (query_id, annotator, session, expires) "
                    "VALUES (?, ?, ?, ?)",
                    (row[1], annotator, key, now + self.lease_s),
                )
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        return row[1]

    # --------------------------------------------------------------------- reading

    def round_labels(self, round_index: int) -> dict[int, list[float]]:
        """Position -> the labels given (skips left out) for every query of a round."""
        rows = self._read(
            "SELECT q.position, a.choice FROM queries q LEFT JOIN answers a "
            "ON a.query_id = q.id AND a.undone_at IS NULL WHERE q.round = ? ORDER BY q.position",
            (round_index,),
        )
        out: dict[int, list[float]] = {}
        for position, choice in rows:
            labels = out.setdefault(position, [])
            label = None if choice is None else CHOICES[choice]
            if label is not None:
                labels.append(label)
        return out

    def round_done(self, round_index: int) -> bool:
        """Every query of the round holds all the answers it needs."""
        (waiting,) = self._read(
            "SELECT COUNT(*) FROM queries q WHERE q.round = ? AND q.answers_needed > "
            "(SELECT COUNT(*) FROM answers a WHERE a.query_id = q.id AND a.undone_at IS NULL)",
            (round_index,),
        )[0]
        return waiting == 0

    def uncommitted_rounds(self) -> list[int]:
        """Rounds holding answered queries whose labels are not in the preference buffer."""
        rows = self._read(
            "SELECT DISTINCT q.round FROM queries q JOIN answers a ON a.query_id = q.id "
            "WHERE a.undone_at IS NULL AND a.choice != 'skip' AND q.buffer_slot IS NULL "
            "ORDER BY q.round"
        )
        return [r[0] for r in rows]

    def mark_committed(self, round_index: int, positions: Sequence[int], slots: Sequence[int]):
        """Link queries to the preference-buffer slots their labels went to."""
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            self._conn.executemany(
                "UPDATE queries SET buffer_slot = ? WHERE round = ? AND position = ?",
                [(int(s), round_index, int(p)) for p, s in zip(positions, slots, strict=True)],
            )
            self._conn.execute("COMMIT")

    def committed_positions(self, round_index: int) -> set[int]:
        rows = self._read(
            "SELECT position FROM queries WHERE round = ? AND buffer_slot IS NOT NULL",
            (round_index,),
        )
        return {r[0] for r in rows}

    def progress(self) -> dict[str, int]:
        """Counts for the page: open queries, answers in the open rounds, all answers."""
        (open_queries,) = self._read("SELECT COUNT(*) FROM queries WHERE closed = 0")[0]
        (answered_open,) = self._read(
            "SELECT COUNT(DISTINCT a.query_id) FROM answers a JOIN queries q "
            "ON q.id = a.query_id WHERE q.closed = 0 AND a.undone_at IS NULL"
        )[0]
        (answers,) = self._read("SELECT COUNT(*) FROM answers WHERE undone_at IS NULL")[0]
        return {"asked_open": open_queries, "answered_open": answered_open, "answers": answers}

    def set_info(self, key: str, value: str) -> None:
        self._write("INSERT OR REPLACE INTO info (key, value) VALUES (?, ?)", (key, value))

    def info(self, key: str, default: str = "") -> str:
        rows = self._read("SELECT value FROM info WHERE key = ?", (key,))
        return rows[0][0] if rows else default

    # ---------------------------------------------------------------------- export

    _EXPORT = (
        "SELECT a.id, a.query_id, q.round, q.position, q.segment0, q.segment1, q.length, "
        "a.annotator, a.choice, a.shown_at, a.answered_at, a.undone_at, q.buffer_slot "
        "FROM answers a JOIN queries q ON q.id = a.query_id ORDER BY a.id"
    )
    EXPORT_FIELDS = (
        "answer_id",
        "query_id",
        "round",
        "position",
        "segment0_first_step",
        "segment1_first_step",
        "length",
        "annotator",
        "choice",
        "shown_at",
        "answered_at",
        "undone_at",
        "buffer_slot",
    )

    def export(self, fmt: str = "csv") -> str:
        """Every answer (undone ones included, marked) as CSV or strict JSON lines (no NaN or
        Infinity: a non-finite time an older version stored is exported as missing)."""
        rows = [
            {k: _finite(v) for k, v in zip(self.EXPORT_FIELDS, r, strict=True)}
            for r in self._read(self._EXPORT)
        ]
        if fmt == "jsonl":
            return "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows)
        if fmt != "csv":
            raise ValueError(f"format must be 'csv' or 'jsonl', got {fmt!r}.")
        out = io.StringIO()
        writer = csv.DictWriter(out, fieldnames=self.EXPORT_FIELDS)
        writer.writeheader()
        writer.writerows({k: spreadsheet_safe(v) for k, v in row.items()} for row in rows)
        return out.getvalue()
