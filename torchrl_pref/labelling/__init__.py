"""Human labelling: a SQLite answer store, the query archive and the browser page."""

from torchrl_pref._extras import require

require("human", "starlette", "uvicorn")

from torchrl_pref.labelling.clips import QueryArchive  # noqa: E402
from torchrl_pref.labelling.db import CHOICES, AnswerError, LabelDB, Query  # noqa: E402
from torchrl_pref.labelling.server import LabelServer, make_app  # noqa: E402

__all__ = ["CHOICES", "AnswerError", "LabelDB", "LabelServer", "Query", "QueryArchive", "make_app"]
