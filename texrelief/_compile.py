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


def int32_on_cpu(device, *sizes: int) -> bool:
    """Whether the compiled functions should get their integer inputs as int32 (or floats): they
    run compiled, on a CPU, and every index below ``max(sizes)`` fits in 31 bits. Inductor's AVX2
    code loads every integer vector through a stack buffer (at::vec's ``loadu(ptr, count)`` has
    no full-vector path: a store-forwarding stall) and emulates int64 compares and conversions
    lane by lane; its float loads are plain."""
    return _state["enabled"] and torch.device(device).type == "cpu" and max(sizes) < 2 ** 31


@contextlib.contextmanager
def compiling(enabled: bool = True):
    """Within this block the :func:`maybe_compiled` functions run compiled (when ``enabled``)."""
    prev = _state["enabled"]
    _state["enabled"] = bool(enabled)
    try:
        yield
    finally:
        _state["enabled"] = prev
