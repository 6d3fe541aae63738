"""Validation helpers and the error types of texrelief.

Every user-facing error is a :class:`TexreliefError` (a ``ValueError``), so a
caller can catch one type; :class:`SceneError` names the scene-file key,
:class:`MapError` names the image file. Messages say what, where and what was
got, e.g. ``render(): cameras has 3 views but material has 2 (expected 1 or 3)``.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any, Iterable, Sequence


class TexreliefError(ValueError):
    """Base class of all user-input errors raised by texrelief."""


class SceneError(TexreliefError):
    """A scene (file or dict) is invalid; the message names the key."""


class MapError(TexreliefError):
    """An image map cannot be used; the message names the file."""


def check_finite_number(value: Any, where: str) -> float:
    """Return ``value`` as a float, or raise naming ``where``.

    A one-element tensor is accepted too (so a scene constant can carry a gradient).
    """
    try:
        import torch
        if isinstance(value, torch.Tensor) and value.numel() == 1 and value.dtype.is_floating_point:
            value = float(value.detach())
    except ImportError:  # pragma: no cover
        pass
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise SceneError(f"{where}: expected a finite number, got {value!r}")
    return v


def check_range(value: Any, where: str, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False) -> float:
    """A finite number inside [lo, hi] (``*_open`` makes that end exclusive)."""
    v = check_finite_number(value, where)
    bad = (lo is not None and (v < lo or (lo_open and v == lo))) or \
          (hi is not None and (v > hi or (hi_open and v == hi)))
    if bad:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise SceneError(f"{where}: expected a value in {lb}{lo if lo is not None else '-inf'}, "
                         f"{hi if hi is not None else 'inf'}{rb}, got {value!r}")
    return v


def check_int(value: Any, where: str, lo: int | None = None, hi: int | None = None) -> int:
    """An integer (bools refused) inside [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise SceneError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise SceneError(f"{where}: expected an integer in [{lo if lo is not None else '-inf'}, "
                         f"{hi if hi is not None else 'inf'}], got {value!r}")
    return int(value)


def usable_device(device, where: str):
    """``device`` as a ``torch.device``, or a :class:`TexreliefError` saying ``where`` it was given
    when torch cannot parse it or allocate on it (no CUDA in this build or machine, no such GPU)."""
    import torch
    try:
        dev = torch.device(device)
        torch.empty(0, device=dev)
    except (RuntimeError, AssertionError, TypeError, ValueError) as e:
        raise TexreliefError(f"{where}: device {str(device)!r} is not usable here: {e}") from None
    return dev


def check_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise SceneError(f"{where}: expected true or false, got {type(value).__name__} {value!r}")
    return value


#: what :func:`env_switch` reads as off / on (case and surrounding spaces ignored)
_OFF, _ON = ("0", "false", "no", "off"), ("1", "true", "yes", "on")


def env_switch(name: str, default: bool = True) -> bool:
    """The on/off environment variable ``name``: ``0 false no off`` / ``1 true yes on`` (any case),
    ``default`` where it is unset or empty; anything else raises, naming the variable and value."""
    text = os.environ.get(name, "").strip().lower()
    if not text:
        return default
    if text in _OFF or text in _ON:
        return text in _ON
    raise TexreliefError(f"environment variable {name}: expected one of {', '.join(_OFF + _ON)}, "
                         f"got {os.environ[name]!r}")


def check_choice(value: Any, where: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise SceneError(f"{where}: expected one of {', '.join(choices)}, got {value!r}")
    return value


def check_vec(value: Any, where: str, n: int = 3, lo: float | None = None,
              hi: float | None = None) -> tuple[float, ...]:
    """A list of ``n`` finite numbers, each inside [lo, hi] when given."""
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise SceneError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return tuple(check_range(x, f"{where}[{i}]", lo, hi) for i, x in enumerate(value))


def check_keys(d: Any, where: str, allowed: Iterable[str]) -> dict:
    """``d`` must be a JSON object whose keys are all in ``allowed``."""
    if not isinstance(d, dict):
        raise SceneError(f"{where or 'scene'}: expected an object, got {type(d).__name__} {d!r}")
    allowed = list(allowed)
    for k in d:
        if k not in allowed:
            prefix = f"{where}." if where else ""
            raise SceneError(f"unknown key '{prefix}{k}' (expected one of: {', '.join(allowed)})")
    return d


def broadcast_count(name_a: str, n_a: int, name_b: str, n_b: int, where: str) -> int:
    """The common batch size of two '1 or B' counts, or an error naming both."""
    if n_a == n_b or n_b == 1:
        return n_a
    if n_a == 1:
        return n_b
    raise TexreliefError(f"{where}: {name_a} has {n_a} views but {name_b} has {n_b} "
                         f"(expected 1 or {max(n_a, n_b)})")


def read_json(path, what: str = "scene file") -> Any:
    """A JSON file's value; errors (:class:`SceneError`) name the file and say what is wrong.

    NaN and Infinity are read as floats, so that the checks of the keys refuse
    them naming the key (``grid: expected an integer, got float nan``).
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise SceneError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a folder, not a {what}") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot be read ({e.strerror})") from None
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not a JSON {what} (not UTF-8 text at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except RecursionError:
        raise SceneError(f"{path}: not a {what} (JSON nested too deeply)") from None
    except ValueError as e:
        raise SceneError(f"{path}: {e}") from None
