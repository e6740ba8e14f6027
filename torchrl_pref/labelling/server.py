"""The labelling page and its JSON API (Starlette), served on localhost by default."""

from __future__ import annotations

import hmac
import json
import socket
import threading
import time
from importlib import resources

from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.middleware.base import BaseHTTPMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import AnswerError, LabelDB

#: Largest request body accepted (an answer is ~100 bytes).
MAX_BODY_BYTES = 4096
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def _error(message: str, status: int) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


class _Guard(BaseHTTPMiddleware):
    """Bounds request sizes and, when a token is set, refuses requests without it."""

    def __init__(self, app, token: str | None) -> None:
        super().__init__(app)
        self.token = token

    async def dispatch(self, request: Request, call_next) -> Response:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return _error(f"request body over {MAX_BODY_BYTES} bytes.", 413)
        if self.token is not None:
            given = request.headers.get("x-label-token") or request.query_params.get("token", "")
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return _error("missing or wrong token (add ?token=... to the URL).", 403)
        return await call_next(request)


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
    if not isinstance(data, dict):
        raise AnswerError("the body must be a JSON object.", 400)
    return data


def _annotator(value) -> str:
    if not isinstance(value, str) or not 1 <= len(value.strip()) <= 64:
        raise AnswerError("annotator must be a name of 1 to 64 characters.", 400)
    return value.strip()


def make_app(db: LabelDB, archive: QueryArchive, token: str | None = None) -> Starlette:
    """The labelling app: ``/`` (the page), ``/api/*`` (JSON), ``/clips/{id}`` (mp4).

    Args:
        db: where queries and answers live.
        archive: the queries' frames and clips.
        token: when set, every request must carry it (``?token=`` or the
            ``X-Label-Token`` header).

    Examples:
        >>> import tempfile
        >>> from starlette.testclient import TestClient
        >>> root = tempfile.mkdtemp()
        >>> app = make_app(LabelDB(root + "/labels.sqlite"), QueryArchive(root))
        >>> TestClient(app).get("/api/next", params={"annotator": "ada"}).json()["query"] is None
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
        query = db.next_query(_annotator(request.query_params.get("annotator")))
        body = state()
        body["query"] = None
        if query is not None:
            body["query"] = {**vars(query), "clip": f"/clips/{query.id}", "served_at": time.time()}
        return JSONResponse(body)

    async def answer(request: Request) -> Response:
        data = await _json_body(request)
        query_id = data.get("query_id")
        if not isinstance(query_id, int) or isinstance(query_id, bool):
            raise AnswerError("query_id must be an integer.", 400)
        shown_at = data.get("shown_at")
        if shown_at is not None and not isinstance(shown_at, int | float):
            raise AnswerError("shown_at must be a number (seconds since the epoch).", 400)
        choice = data.get("choice")
        if not isinstance(choice, str):
            raise AnswerError("choice must be a string.", 400)
        answer_id = db.answer(query_id, _annotator(data.get("annotator")), choice, shown_at)
        return JSONResponse({"saved": True, "answer_id": answer_id, **state()})

    async def undo(request: Request) -> Response:
        data = await _json_body(request)
        query_id = db.undo(_annotator(data.get("annotator")))
        return JSONResponse({"undone": query_id, **state()})

    async def clip(request: Request) -> Response:
        query = db.query(request.path_params["query_id"])
        if query is None:
            return _error(f"unknown query {request.path_params['query_id']}.", 404)
        path = archive.clip(query.id, query.round, query.position)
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
        middleware=[Middleware(_Guard, token=token)],
        exception_handlers={AnswerError: refused},
    )


class LabelServer:
    """The labelling app served by uvicorn in a background thread.

    Args:
        db: where queries and answers live.
        archive: the queries' frames and clips.
        host: address to bind; anything but localhost requires a ``token``.
        port: port to bind; 0 picks a free one (see ``url``).
        token: the token every request must carry (see :func:`make_app`).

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
    ) -> None:
        if host not in LOCAL_HOSTS and not token:
            raise ValueError(
                f"binding the labelling page to host={host!r} exposes it beyond this machine: "
                "set a token (teacher.token=... or --token)."
            )
        import uvicorn

        self.app = make_app(db, archive, token=token)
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
        config = uvicorn.Config(self.app, log_level="warning", lifespan="off")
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
