"""Running a command over many photos: a progress bar, and a failure that never stops the
batch."""

import sys
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from caustic_fit.cli.args import PROG, message
from caustic_fit.errors import InputError, RunError

__all__ = ["each_photo", "progress_bar"]


def progress_bar(total, what):
    """A rich progress bar on stderr (silent when stderr is not a terminal, or for one item)."""
    return Progress(TextColumn(f"{what} [progress.description]{{task.description}}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True), transient=True,
                    disable=total < 2 or not sys.stderr.isatty())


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
                    print(f"{PROG}: failed: {photo}: the fit did not converge: "
                          f"{doc['fit']['message']}", file=sys.stderr)
                    code = max(code, 1)
            except (InputError, RunError, OSError) as err:
                kind = 1 if isinstance(err, RunError) else 2
                text = err.strerror if isinstance(err, OSError) and err.strerror else message(err)
                named = text if str(photo) in text else f"{photo}: {text}"
                print(f"{PROG}: {'failed' if kind == 1 else 'error'}: {named}", file=sys.stderr)
                doc = {"photo": str(photo), "error": text, "exit_code": kind}
                code = max(code, kind)
            docs.append(doc)
            bar.advance(task)
    return docs, code
