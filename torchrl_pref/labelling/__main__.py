"""Label a run's queries in the browser, or export its answers.

    python -m torchrl_pref.labelling serve runs/demo/seed0/human   # then open the URL
    python -m torchrl_pref.labelling export runs/demo/seed0/human --format jsonl -o answers.jsonl

``serve`` shows the queries still pending in a run's label database (a running
recipe with ``teacher.serve=false``, or a stopped one: answers given offline reach
the preference buffer when the run resumes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import LabelDB
from torchrl_pref.labelling.server import LabelServer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m torchrl_pref.labelling")
    commands = parser.add_subparsers(dest="command", required=True)
    serve = commands.add_parser("serve", help="serve the labelling page for a run")
    serve.add_argument("root", type=Path, help="the human teacher's directory of a run")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8765)
    serve.add_argument(
        "--token",
        default=None,
        help="default: a random one, in the printed URL; '' for none (localhost only)",
    )
    export = commands.add_parser("export", help="write every answer as CSV or JSON lines")
    export.add_argument("root", type=Path)
    export.add_argument("--format", choices=("csv", "jsonl"), default="csv")
    export.add_argument("-o", "--output", type=Path, default=None, help="file (default stdout)")
    args = parser.parse_args(argv)

    database = args.root / "labels.sqlite"
    if LabelDB.is_new(database):  # never created here: an emptied one holds no answers
        parser.error(
            f"{database} does not exist or is empty: pass the directory a HumanTeacher wrote "
            "(or restore the file)."
        )
    db = LabelDB(database)
    if args.command == "export":
        text = db.export(args.format)
        if args.output is None:
            sys.stdout.write(text)
        else:
            args.output.write_text(text)
        return 0
    server = LabelServer(db, QueryArchive(args.root / "queries"), args.host, args.port, args.token)
    server.start()
    print(f"labelling page: {server.url}  (Ctrl+C to stop)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
