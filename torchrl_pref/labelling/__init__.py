"""Human labelling: a SQLite answer store, the query archive and the browser page."""

from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import CHOICES, AnswerError, LabelDB, Query
from torchrl_pref.labelling.server import LabelServer, make_app

__all__ = ["CHOICES", "AnswerError", "LabelDB", "LabelServer", "Query", "QueryArchive", "make_app"]
