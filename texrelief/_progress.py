"""Progress bars (tqdm) on stderr, drawn so that a log file reads as well as a terminal.

tqdm draws a bar opened while another is open (``texrelief figures``' bar, then the parallax
study's) one line lower, moving the cursor there and back with ``ESC [ A``. On a terminal that
keeps both bars in view; in a CI log or a file redirected from stderr the codes are written as
they are, around every update. Where stderr is not a terminal each bar is drawn on the current line
(``position=0``) instead: no cursor codes, and each update is a ``\\r``-separated line of its own.
"""
from __future__ import annotations

import sys


def _stderr_is_terminal() -> bool:
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):  # replaced by an object without isatty(), or closed
        return False


def progress_bar(*, auto: bool = True, **kwargs):
    """``tqdm(**kwargs)`` on stderr (``tqdm.auto``'s widget in a notebook when ``auto``); where
    stderr is not a terminal, at ``position=0`` unless ``kwargs`` say otherwise."""
    if auto:
        from tqdm.auto import tqdm
    else:
        from tqdm import tqdm
    if not _stderr_is_terminal():
        kwargs.setdefault("position", 0)
    return tqdm(**kwargs)
