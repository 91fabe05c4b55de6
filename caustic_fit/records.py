"""A batch's records: one JSON document a line, appended as each photo finishes, and the
flat CSV table written from them."""

import csv
import io
import json
import os
from pathlib import Path

from caustic_fit.files import write_atomic

__all__ = ["append_jsonl", "read_jsonl", "write_csv"]


def append_jsonl(path: str | os.PathLike, doc: dict) -> None:
    """Append ``doc`` as one line to the JSON Lines file ``path``, flushed and fsynced, so
    that a batch killed at any moment keeps every document it finished.

    Raises:
        ValueError: ``doc`` holds a NaN or an infinity. OSError: the file cannot be written.
    """
    line = json.dumps(doc, allow_nan=False, separators=(",", ":")) + "\n"
    with open(path, "ab") as f:
        if f.tell() > 0:  # a line cut by a killed batch must not swallow this one
            with open(path, "rb") as g:
                g.seek(-1, os.SEEK_END)
                if g.read(1) != b"\n":
                    line = "\n" + line
        f.write(line.encode())
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike) -> list:
    """The documents of a JSON Lines file, in order; [] for a missing file. A line that
    is not valid JSON (the last one of a batch killed while writing it) is left out."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def write_csv(path: str | os.PathLike, columns, rows) -> None:
    """Write a CSV table (a header of ``columns``, then ``rows``) atomically; "-" is
    stdout."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    text = buf.getvalue()
    if str(path) == "-":
        print(text, end="")  # noqa: T201  (the table is the command's output)
        return
    write_atomic(path, lambda f: f.write(text.encode()))
