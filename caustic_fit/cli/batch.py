"""Running a command over many photos: progress (a bar on a terminal, a plain line every
few seconds otherwise), and a failure that never stops the batch."""

import sys
import time
from pathlib import Path

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from caustic_fit.cli.args import OUTLINE_HINT, PROG, hint, message
from caustic_fit.errors import InputError, RunError

__all__ = ["BatchProgress", "each_photo", "exit_code", "progress_bar", "report_failure"]


def progress_bar(total, what):
    """A rich progress bar on stderr (silent when stderr is not a terminal, or for one item)."""
    return Progress(TextColumn(f"{what} [progress.description]{{task.description}}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True), transient=True,
                    disable=total < 2 or not sys.stderr.isatty())


class BatchProgress:
    """Photos done and failed, and the time left, as the documents of a batch arrive.

    On a terminal a bar; otherwise (a batch job, a log file) one plain line on stderr
    every ``every`` seconds and one at the end. Nothing for a batch of one photo.
    """

    def __init__(self, total, what, already=(), every=5.0, stream=None):
        """``already``: the documents of the photos done before (a resumed batch)."""
        self.total, self.what, self.every = total, what, every
        self.stream = sys.stderr if stream is None else stream
        self.done = self.already = len(already)
        self.failed = sum(d.get("exit_code", 0) > 0 for d in already)
        self.quiet = total < 2
        self.tty = self.stream.isatty()
        self.started = self.last = time.monotonic()
        self.bar = None
        self.said = None  # the count of the last plain line

    def __enter__(self):
        if not self.quiet and self.tty:
            self.bar = Progress(
                TextColumn(f"{self.what} [progress.description]{{task.description}}"),
                BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[failed]} failed"),
                TimeRemainingColumn(), console=Console(file=self.stream), transient=True)
            self.bar.__enter__()
            self.task = self.bar.add_task("", total=self.total, completed=self.done,
                                          failed=self.failed)
        return self

    def add(self, doc):
        """Count one photo's document (its "exit_code" > 0 is a failure)."""
        self.done += 1
        self.failed += doc.get("exit_code", 0) > 0
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done, failed=self.failed,
                            description=Path(str(doc.get("photo", ""))).name)
        elif not self.quiet and time.monotonic() - self.last >= self.every:
            self._line()

    def _line(self):
        self.last, self.said = time.monotonic(), self.done
        new, left = self.done - self.already, self.total - self.done
        eta = (self.last - self.started) / new * left if new else float("nan")
        when = f", {_duration(eta)} left" if new and left else ""
        print(f"{self.what}: {self.done}/{self.total} photos done, {self.failed} failed{when}",
              file=self.stream, flush=True)

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.__exit__(*exc)
        elif not self.quiet and self.said != self.done:
            self._line()
        return False


def _duration(seconds):
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def exit_code(doc):
    """The exit code a photo's document stands for: 0 ok; 1 the work failed, the fit did
    not converge or is ambiguous, or its overlay was not written; 2 bad input."""
    status = doc.get("status")
    if status == "error":
        return 2
    if status in ("failed", "not converged", "ambiguous"):
        return 1
    overlay = doc.get("overlay")
    return 1 if overlay and overlay.get("error") else 0


def report_failure(doc):
    """One line on stderr for a photo whose document says it failed."""
    if doc.get("exit_code", 0) == 0:
        return
    photo = doc.get("photo")
    if "error" in doc:
        kind = "error" if doc["exit_code"] == 2 else "failed"
        text = doc["error"] + hint(doc.get("error_type"))
        named = text if str(photo) in text else f"{photo}: {text}"
        print(f"{PROG}: {kind}: {named}", file=sys.stderr)
    elif doc.get("overlay") and doc["overlay"]["error"]:
        print(f"{PROG}: failed: {photo}: the overlay {doc['overlay']['path']} was not "
              f"written ({doc['overlay']['error']}); the fit is kept", file=sys.stderr)
    elif doc["fit"].get("ambiguous"):
        print(f"{PROG}: failed: {photo}: {doc['fit']['message']}", file=sys.stderr)
    else:
        # the fit may have run on a wrong outline: the one flag that mends that
        found = not (doc.get("outline") or {}).get("by_hand", True)
        print(f"{PROG}: failed: {photo}: the fit did not converge: {doc['fit']['message']}"
              + (OUTLINE_HINT if found else ""), file=sys.stderr)


def each_photo(photos, work, what):
    """Run ``work(photo)`` -> doc for every photo with a progress bar; a failure is
    recorded (one line on stderr) and the batch goes on.

    Returns:
        (docs, exit code): a failed photo's doc is ``{"photo", "error", "exit_code"}``; the
        code is the worst of the photos' (0, 1 for a failed or unconverged fit, 2 for bad
        input).
    """
    docs, code = [], 0
    with progress_bar(len(photos), what) as bar:
        task = bar.add_task("", total=len(photos))
        for photo in photos:
            bar.update(task, description=Path(photo).name)
            try:
                doc = work(photo)
                if not doc["fit"]["converged"]:
                    report_failure({**doc, "exit_code": 1})
                    code = max(code, 1)
            except (InputError, RunError, OSError) as err:
                kind = 1 if isinstance(err, RunError) else 2
                text = err.strerror if isinstance(err, OSError) and err.strerror else message(err)
                doc = {"photo": str(photo), "error": text, "exit_code": kind}
                report_failure(doc)
                code = max(code, kind)
            except Exception as err:  # a bug or no memory in one photo: the batch goes on
                doc = {"photo": str(photo), "exit_code": 1,
                       "error": f"internal error: {type(err).__name__}: {err}"}
                report_failure(doc)
                code = max(code, 1)
            docs.append(doc)
            bar.advance(task)
    return docs, code
