"""The labelling page and its JSON API (Starlette), served on localhost by default."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import json
import logging
import re
import secrets
import socket
import threading
import time
from collections.abc import Sequence
from importlib import resources

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.base import BaseHTTPMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import MAX_ID, AnswerError, LabelDB, check_annotator, check_time

log = logging.getLogger(__name__)

#: Largest request body accepted (an answer is ~100 bytes).
MAX_BODY_BYTES = 4096
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
#: The cookie naming a browser's labelling session (see :class:`LabelDB`).
SESSION_COOKIE = "label_session"
_SESSION_FORMAT = re.compile(r"[A-Za-z0-9_-]{20,64}")
_SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


def _error(message: str, status: int) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _host_name(host_header: str) -> str:
    """``localhost`` of ``localhost:8765``, ``::1`` of ``[::1]:8765``."""
    if host_header.startswith("["):
        return host_header[1 : host_header.find("]")]
    return host_header.rsplit(":", 1)[0] if host_header.count(":") == 1 else host_header


def _inline_hashes(page: str, tag: str) -> list[str]:
    blocks = re.findall(rf"<{tag}>(.*?)</{tag}>", page, flags=re.S)
    return [
        "'sha256-" + base64.b64encode(hashlib.sha256(b.encode()).digest()).decode() + "'"
        for b in blocks
    ]


def content_security_policy(page: str) -> str:
    """The page's CSP: its own inline script and style (by hash), media and API, nothing else."""
    return (
        "default-src 'none'; "
        f"script-src {' '.join(_inline_hashes(page, 'script'))}; "
        f"style-src {' '.join(_inline_hashes(page, 'style'))}; "
        "media-src 'self'; connect-src 'self'; img-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    )


class _Guard(BaseHTTPMiddleware):
    """What every request passes before the app sees it, and the headers every answer gets.

    * a body of at most ``MAX_BODY_BYTES``;
    * the token, when set;
    * a ``Host`` among ``allowed_hosts`` (DNS rebinding: a foreign site resolving
      its name to 127.0.0.1 sends its own name);
    * for state-changing methods: no foreign ``Origin`` or cross-site
      ``Sec-Fetch-Site``, and a JSON content type (which a cross-site form or
      ``text/plain`` fetch cannot send without a CORS preflight, never granted);
    * a session cookie, issued when missing (HttpOnly, SameSite=Strict).
    """

    def __init__(self, app, token: str | None, allowed_hosts, csp: str) -> None:
        super().__init__(app)
        self.token, self.csp = token, csp
        self.allowed_hosts = None if allowed_hosts is None else set(allowed_hosts)

    def _refusal(self, request: Request) -> Response | None:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return _error(f"request body over {MAX_BODY_BYTES} bytes.", 413)
        if self.allowed_hosts is not None:
            host = _host_name(request.headers.get("host", ""))
            if host not in self.allowed_hosts:
                return _error(
                    f"Host {host!r} is not one this page is served as "
                    f"({', '.join(sorted(self.allowed_hosts))}).",
                    403,
                )
        if self.token is not None:
            given = request.headers.get("x-label-token") or request.query_params.get("token", "")
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return _error("missing or wrong token (add ?token=... to the URL).", 403)
        if request.method not in _SAFE_METHODS:
            origin = request.headers.get("origin")
            own = {f"{scheme}://{request.headers.get('host', '')}" for scheme in ("http", "https")}
            if origin is not None and origin not in own:
                return _error(f"cross-site request from Origin {origin!r} refused.", 403)
            if request.headers.get("sec-fetch-site", "same-origin") not in ("same-origin", "none"):
                return _error("cross-site request refused (Sec-Fetch-Site).", 403)
            media = request.headers.get("content-type", "").split(";")[0].strip().lower()
            if media != "application/json":
                return _error(f"Content-Type must be application/json, got {media!r}.", 415)
        return None

    async def dispatch(self, request: Request, call_next) -> Response:
        response = self._refusal(request)
        if response is None:
            session = request.cookies.get(SESSION_COOKIE, "")
            issued = not _SESSION_FORMAT.fullmatch(session)
            if issued:
                session = secrets.token_urlsafe(24)
            request.state.session = session
            try:
                response = await call_next(request)
            except Exception:  # a fault of ours: still a JSON reply with the headers below
                log.exception("labelling server fault on %s %s", request.method, request.url.path)
                response = _error("internal error: the answer was not saved.", 500)
            if issued:
                response.set_cookie(
                    SESSION_COOKIE, session, httponly=True, samesite="strict", path="/"
                )
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Content-Security-Policy"] = self.csp
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["Referrer-Policy"] = "no-referrer"  # the URL may carry the token
        response.headers["Cache-Control"] = "no-store"
        return response


async def _json_body(request: Request) -> dict:
    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_BODY_BYTES:
            raise AnswerError(f"request body over {MAX_BODY_BYTES} bytes.", 413)
    try:
        data = json.loads(body or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise AnswerError(f"the body is not JSON: {err}.", 400) from err
    except RecursionError as err:
        raise AnswerError("the body is nested too deeply.", 400) from err
    if not isinstance(data, dict):
        raise AnswerError("the body must be a JSON object.", 400)
    return data


def _query_id(value) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise AnswerError("query_id must be an integer.", 400)
    if not 0 <= value <= MAX_ID:
        raise AnswerError(f"unknown query {value}.", 404)
    return value


def _annotator(value) -> str:
    if not isinstance(value, str):
        raise AnswerError("annotator must be a name of 1 to 64 characters.", 400)
    return check_annotator(value.strip())


def make_app(
    db: LabelDB,
    archive: QueryArchive,
    token: str | None = None,
    allowed_hosts: Sequence[str] | None = LOCAL_HOSTS,
) -> Starlette:
    """The labelling app: ``/`` (the page), ``/api/*`` (JSON), ``/clips/{id}`` (mp4).

    Args:
        db: where queries and answers live.
        archive: the queries' frames and clips.
        token: when set, every request must carry it (``?token=`` or the
            ``X-Label-Token`` header).
        allowed_hosts: the names the page may be asked for in ``Host``
            (localhost by default); None accepts any (behind a token).

    Examples:
        >>> import tempfile
        >>> from starlette.testclient import TestClient
        >>> root = tempfile.mkdtemp()
        >>> app = make_app(LabelDB(root + "/labels.sqlite"), QueryArchive(root))
        >>> client = TestClient(app, base_url="http://localhost")
        >>> client.get("/api/next", params={"annotator": "ada"}).json()["query"] is None
        True
    """
    page = resources.files("torchrl_pref.labelling").joinpath("page.html").read_text()

    async def index(request: Request) -> Response:
        return HTMLResponse(page)

    def state() -> dict:
        return {
            "progress": db.progress(),
            "status": db.info("status", "no run is publishing queries"),
            "budget": db.info("budget"),
        }

    async def next_query(request: Request) -> Response:
        who = _annotator(request.query_params.get("annotator"))
        query = db.next_query(who, session=request.state.session)
        body = state()
        body["query"] = None
        if query is not None:
            body["query"] = {**vars(query), "clip": f"/clips/{query.id}", "served_at": time.time()}
        return JSONResponse(body)

    async def answer(request: Request) -> Response:
        data = await _json_body(request)
        query_id = _query_id(data.get("query_id"))
        shown_at = check_time(data.get("shown_at"), "shown_at")  # finite, in range
        choice = data.get("choice")
        if not isinstance(choice, str):
            raise AnswerError("choice must be a string.", 400)
        who = _annotator(data.get("annotator"))
        answer_id = db.answer(query_id, who, choice, shown_at, session=request.state.session)
        return JSONResponse({"saved": True, "answer_id": answer_id, **state()})

    async def undo(request: Request) -> Response:
        data = await _json_body(request)
        query_id = db.undo(_annotator(data.get("annotator")), session=request.state.session)
        return JSONResponse({"undone": query_id, **state()})

    async def clip(request: Request) -> Response:
        query = db.query(request.path_params["query_id"])
        if query is None:
            return _error(f"unknown query {request.path_params['query_id']}.", 404)
        # rendered on a worker thread: every other request is answered meanwhile
        path = await run_in_threadpool(archive.clip, query.id, query.round, query.position)
        return FileResponse(path, media_type="video/mp4")

    async def export(request: Request) -> Response:
        fmt = request.query_params.get("format", "csv")
        if fmt not in ("csv", "jsonl"):
            return _error(f"format must be 'csv' or 'jsonl', got {fmt!r}.", 400)
        media = "text/csv" if fmt == "csv" else "application/x-ndjson"
        return Response(db.export(fmt), media_type=media)

    async def refused(request: Request, exc: AnswerError) -> Response:
        return _error(str(exc), exc.status)

    return Starlette(
        routes=[
            Route("/", index),
            Route("/api/next", next_query),
            Route("/api/answer", answer, methods=["POST"]),
            Route("/api/undo", undo, methods=["POST"]),
            Route("/api/export", export),
            Route("/clips/{query_id:int}", clip),
        ],
        middleware=[
            Middleware(
                _Guard, token=token, allowed_hosts=allowed_hosts, csp=content_security_policy(page)
            )
        ],
        # Starlette types every handler for any Exception; this one is keyed to AnswerError
        exception_handlers={AnswerError: refused},  # type: ignore[dict-item]
    )


#: A request's head and body must arrive whole within this many seconds of the connection
#: opening or of the previous answer on it (uvicorn has no such limit: a client that sends
#: half a request held its connection, and a file descriptor, for ever).
READ_TIMEOUT_S = 10.0
#: An idle kept-alive connection is closed after this many seconds (uvicorn's own timer).
KEEP_ALIVE_S = 5
#: Connections waiting to be accepted (the listen queue), also the most accepted at once.
BACKLOG = 128


def default_max_connections() -> int:
    """Connections served at once: half the file descriptors (``ulimit -n``) left after 64
    for the run's own files and one burst of ``BACKLOG`` accepts, at most 1024; past it
    the slowest reader is dropped (:func:`timed_protocol`)."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    soft = 4096 if soft == resource.RLIM_INFINITY else soft
    return max(8, min(1024, (soft - 64 - BACKLOG) // 2))


def timed_protocol(read_timeout_s: float, max_connections: int) -> type:
    """uvicorn's h11 protocol with a read deadline and a cap on connections.

    * A connection that has not sent a whole request (head and body) ``read_timeout_s``
      after it opened or after its previous answer gets ``408`` and is closed; a request
      being answered (a clip rendering) is never cut.
    * Past ``max_connections`` open connections, a new one closes the connection that has
      waited longest for its request's bytes (a stalled client; never one being
      answered), so a flood of half-sent requests can neither exhaust the file
      descriptors nor lock a labeller out; with every connection busy answering, the new
      one is closed.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    owing = (h11.IDLE, h11.SEND_BODY)  # the client's states while it owes us bytes

    class TimedH11Protocol(H11Protocol):
        _read_timer: asyncio.TimerHandle | None = None
        _waiting_since = 0.0

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()
            if len(self.connections) > max_connections:
                stalled = [
                    c
                    for c in self.connections
                    if isinstance(c, TimedH11Protocol) and c is not self and c._stalled()
                ]
                if stalled:
                    min(stalled, key=lambda c: c._waiting_since)._time_out()
                else:
                    self._time_out()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request has its own deadline

        def _arm(self) -> None:
            self._disarm()
            self._waiting_since = time.monotonic()
            self._read_timer = self.loop.call_later(read_timeout_s, self._deadline)

        def _disarm(self) -> None:
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def _stalled(self) -> bool:
            return not self.transport.is_closing() and self.conn.their_state in owing

        def _deadline(self) -> None:
            self._read_timer = None
            if self._stalled():
                self._time_out()

        def _time_out(self) -> None:
            self._disarm()
            if self.transport.is_closing():
                return
            started = self.cycle is not None and self.cycle.response_started
            if not started or self.cycle.response_complete:
                self.transport.write(
                    b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\n"
                    b"connection: close\r\n\r\n"
                )
            self.transport.close()

    return TimedH11Protocol


class LabelServer:
    """The labelling app served by uvicorn in a background thread.

    Args:
        db: where queries and answers live.
        archive: the queries' frames and clips.
        host: address to bind; anything but localhost requires a ``token``.
        port: port to bind; 0 picks a free one (see ``url``).
        token: the token every request must carry (see :func:`make_app`). None
            (the default) draws one, as Jupyter does; ``url`` carries it. ``""``
            serves without a token, on localhost only.
        allowed_hosts: the ``Host`` names accepted; defaults to localhost's when
            bound to localhost, to any name (the token guards it) otherwise.
        read_timeout_s: how long a connection may take to send a whole request
            (:func:`timed_protocol`); idle kept-alive connections close after ``KEEP_ALIVE_S``.
        max_connections: connections served at once (default:
            :func:`default_max_connections`, from ``ulimit -n``).

    Examples:
        >>> import tempfile, urllib.request
        >>> root = tempfile.mkdtemp()
        >>> server = LabelServer(LabelDB(root + "/l.sqlite"), QueryArchive(root), port=0).start()
        >>> urllib.request.urlopen(server.url).status
        200
        >>> server.stop()
    """

    def __init__(
        self,
        db: LabelDB,
        archive: QueryArchive,
        host: str = "127.0.0.1",
        port: int = 8765,
        token: str | None = None,
        allowed_hosts: Sequence[str] | None = None,
        read_timeout_s: float = READ_TIMEOUT_S,
        max_connections: int | None = None,
    ) -> None:
        if not (isinstance(read_timeout_s, int | float) and 0 < read_timeout_s <= 3600):
            raise ValueError(f"read_timeout_s must be in (0, 3600] s, got {read_timeout_s!r}.")
        max_connections = default_max_connections() if max_connections is None else max_connections
        if not (isinstance(max_connections, int) and max_connections >= 1):
            raise ValueError(f"max_connections must be an integer >= 1, got {max_connections!r}.")
        local = host in LOCAL_HOSTS
        if token == "" and not local:
            raise ValueError(
                f"binding the labelling page to host={host!r} exposes it beyond this machine: "
                "it needs a token (leave teacher.token / --token unset to draw one)."
            )
        token = secrets.token_urlsafe(16) if token is None else token or None
        if allowed_hosts is None and local:
            allowed_hosts = LOCAL_HOSTS
        import uvicorn

        self.app = make_app(db, archive, token=token, allowed_hosts=allowed_hosts)
        self.host, self.token = host, token
        self._socket = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._socket.bind((host, port))
        except OSError as err:
            self._socket.close()
            raise OSError(
                f"cannot serve the labelling page on {host}:{port} ({err.strerror}); choose "
                "another port (teacher.port=..., or 0 for a free one)."
            ) from err
        self.port = self._socket.getsockname()[1]
        config = uvicorn.Config(
            self.app,
            log_level="warning",
            lifespan="off",
            http=timed_protocol(read_timeout_s, max_connections),
            timeout_keep_alive=KEEP_ALIVE_S,
            backlog=BACKLOG,  # accepts come in bursts of at most this many descriptors
        )
        self._server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        suffix = f"/?token={self.token}" if self.token else "/"
        return f"http://{host}:{self.port}{suffix}"

    def start(self) -> LabelServer:
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._socket]}, daemon=True
        )
        self._thread.start()
        deadline = time.time() + 10
        while not self._server.started:
            if time.time() > deadline or not self._thread.is_alive():
                raise RuntimeError(f"the labelling server did not start on {self.url}.")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
        self._socket.close()
