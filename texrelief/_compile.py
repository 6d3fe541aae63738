"""Opt-in ``torch.compile`` of the hot tensor functions.

The functions decorated with :func:`maybe_compiled` run eagerly unless a render
asks for compilation (``render(..., compile=True)``, ``texrelief render
--compile``); then each is compiled once with ``dynamic=True`` (no recompile for
new sizes). The first compiled call costs seconds to a minute (Inductor keeps
an on-disk cache, so later processes start faster); eager stays the default
so that a first ``texrelief render`` is quick.
"""
from __future__ import annotations

import contextlib
import functools

import torch

_state = {"enabled": False}
_compiled: dict = {}


def maybe_compiled(fn):
    """Run ``fn`` eagerly, or as ``torch.compile(fn, dynamic=True)`` inside :func:`compiling`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not _state["enabled"]:
            return fn(*args, **kwargs)
        c = _compiled.get(fn)
        if c is None:
            c = _compiled[fn] = torch.compile(fn, dynamic=True)
        return c(*args, **kwargs)
    wrapper.eager = fn
    return wrapper


def enabled() -> bool:
    """Whether the :func:`maybe_compiled` functions run compiled now."""
    return _state["enabled"]


@contextlib.contextmanager
def compiling(enabled: bool = True):
    """Within this block the :func:`maybe_compiled` functions run compiled (when ``enabled``)."""
    prev = _state["enabled"]
    _state["enabled"] = bool(enabled)
    try:
        yield
    finally:
        _state["enabled"] = prev
