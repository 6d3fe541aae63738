"""An emulated CUDA device for the tests, on a machine without one (CI's).

Inside :func:`fake_cuda`, a tensor asked for on ``cuda`` is a CPU tensor wrapped in
:class:`FakeCuda`, which says ``device(type='cuda', index=0)`` and computes on the CPU; every
operation (those that C++ makes itself too, through a dispatch mode) refuses, as CUDA does, to mix
such a tensor with a CPU tensor of one element or more (a 0-d CPU tensor is a scalar to CUDA; index
tensors may be on the CPU; copies cross over); ``.numpy()`` of one fails as it does on a GPU; and
``torch.cuda``'s queries answer as for one free GPU. So texrelief's CUDA code paths (their chunk
sizes, memory queries, synchronisations and device handling) run in CI and a tensor left on the
wrong device fails there, not on a GPU lent for minutes. What it cannot check: CUDA's own kernels
(their rounding, TF32), streams, autograd on the device (not emulated), speed.

``syncs`` counts the operations that make a GPU wait for the host (``item``, ``nonzero``, ...),
``kernels`` those that would launch work on it (every ATen operation but views, aliases and scalar
reads: on a GPU each costs a few microseconds of launch, which bounds a call's views per second).

Built on torch's tensor-subclass and dispatch-mode hooks (``_make_wrapper_subclass``,
``TorchDispatchMode``, ``TorchFunctionMode``), as torch's own FakeTensor is.
"""
from __future__ import annotations

import contextlib
from unittest import mock

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves, tree_map

CUDA = torch.device("cuda", 0)
#: operations that wait for the device: their counts, reset by :func:`fake_cuda`
SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "unique", "_unique2", "unique_consecutive",
            "equal", "is_nonzero"}
syncs: dict = {}
#: operations that would launch a kernel, by name: reset by :func:`fake_cuda`
kernels: dict = {}
#: operations that launch nothing: views and aliases (``func.is_view`` covers the rest), scalar reads
_NO_KERNEL = {"detach", "alias", "lift_fresh", "_local_scalar_dense"}


class Mismatch(RuntimeError):
    """A CUDA tensor and a CPU tensor in one operation (CUDA: 'Expected all tensors to be on the
    same device')."""


class FakeCuda(torch.Tensor):
    """A CPU tensor ``elem`` that says it is on CUDA."""

    @staticmethod
    def __new__(cls, elem: torch.Tensor):
        r = torch.Tensor._make_wrapper_subclass(cls, elem.shape, strides=elem.stride(),
                                                storage_offset=elem.storage_offset(), dtype=elem.dtype,
                                                device=CUDA, requires_grad=elem.requires_grad)
        r.elem = elem
        return r

    def __repr__(self):
        return f"FakeCuda({self.elem!r})"

    def numpy(self, *args, **kwargs):
        raise TypeError("can't convert cuda:0 device type tensor to numpy. Use Tensor.cpu() to copy the tensor "
                        "to host memory first.")

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        return _run(func, args, kwargs or {})


def _is_cuda(d) -> bool:
    return isinstance(d, (str, torch.device)) and torch.device(d).type == "cuda"


def _wrap(out):
    return tree_map(lambda x: FakeCuda(x) if isinstance(x, torch.Tensor) and not isinstance(x, FakeCuda) else x, out)


def _unwrap(tree):
    return tree_map(lambda x: x.elem if isinstance(x, FakeCuda) else x, tree)


def _check_mixed(where, tensors) -> None:
    bad = [t for t in tensors if not isinstance(t, FakeCuda) and (t.dim() > 0 or t.device.type != "cpu")]
    if bad:
        raise Mismatch(f"{where}: CUDA tensors mixed with CPU tensors of shapes {[tuple(t.shape) for t in bad]}")


def _run(func, args, kwargs):
    """One ATen operation: on the wrapped CPU tensors, its result wrapped where it is on 'CUDA'."""
    name = func.overloadpacket.__name__
    if name in SYNC_OPS:
        syncs[name] = syncs.get(name, 0) + 1
    if not (func.is_view or name in _NO_KERNEL):
        kernels[name] = kernels.get(name, 0) + 1
    leaves = [x for x in tree_leaves((args, kwargs)) if isinstance(x, torch.Tensor)]
    on_gpu = any(isinstance(x, FakeCuda) for x in leaves)
    if on_gpu and name not in ("copy_", "_to_copy", "set_", "lift_fresh", "lift_fresh_copy"):
        others = leaves
        if name in ("index", "index_put", "index_put_", "_index_put_impl_"):  # (CPU indices are moved over)
            idx = args[1] if len(args) > 1 else kwargs.get("indices", ())
            ids = {id(t) for t in (idx if isinstance(idx, (list, tuple)) else [idx]) if isinstance(t, torch.Tensor)}
            others = [t for t in leaves if id(t) not in ids]
        _check_mixed(func, others)
    a, k = _unwrap((args, kwargs))
    if "device" in k:  # a factory or a move: its result where it asks
        out_gpu = _is_cuda(k["device"])
        if out_gpu:
            k["device"] = torch.device("cpu")
    elif name.endswith("_"):  # in place: where its first argument is
        out_gpu = bool(args) and isinstance(args[0], FakeCuda)
    else:
        out_gpu = on_gpu
    out = func(*a, **k)
    if not out_gpu or name == "_local_scalar_dense":
        return out
    return _wrap(out)


class _Functions(TorchFunctionMode):
    """What the dispatch mode does not see: factories and moves to 'cuda' parsed in Python (made
    on the CPU and wrapped), indexing, and the bindings that set a CUDA device guard themselves
    (``contiguous``, ``tolist``, ...), run on the wrapped tensors."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        wrap = False
        if _is_cuda(kwargs.get("device")):
            kwargs["device"], wrap = "cpu", True
        if func is torch.Tensor.cuda:
            func, args, wrap = torch.Tensor.to, (args[0], "cpu"), True
        if func is torch.Tensor.to:
            rest = []
            for x in args[1:]:
                if _is_cuda(x):
                    x, wrap = "cpu", True
                elif isinstance(x, FakeCuda):  # .to(other): its device
                    x, wrap = x.elem, True
                rest.append(x)
            args = (args[0].elem if wrap and isinstance(args[0], FakeCuda) else args[0], *rest)
        leaves = [x for x in tree_leaves((args, kwargs)) if isinstance(x, torch.Tensor)]
        if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__) and any(isinstance(x, FakeCuda) for x in leaves):
            if func is torch.Tensor.__setitem__ and isinstance(args[2], torch.Tensor):
                _check_mixed("__setitem__", [args[2]])
            a, k = _unwrap((args, kwargs))
            out = func(*a, **k)
            return _wrap(out) if func is torch.Tensor.__getitem__ else out
        try:
            out = func(*args, **kwargs)
        except (RuntimeError, AssertionError) as e:
            text = str(e)
            # (a CPU build: "not linked with support for cuda devices"; a CUDA build without a GPU or
            # driver: "CUDA driver version is insufficient", "no CUDA GPUs are available", ...)
            if not any(isinstance(x, FakeCuda) for x in leaves) or "same device" in text or not (
                    "cuda" in text.lower() or "not supported for tensor subclasses" in text):
                raise
            _check_mixed(func, leaves)
            a, k = _unwrap((args, kwargs))
            return _wrap(func(*a, **k))
        return _wrap(out) if wrap else out


class _Ops(TorchDispatchMode):
    """Every ATen operation, those C++ makes itself too (a scalar tensor on the condition's device)."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        return _run(func, args, kwargs or {})


def _forget_cuda_caches() -> None:
    """Drop texrelief's per-device caches of 'CUDA' (their tensors are emulated ones): the entries
    keyed by a CUDA device of every module-level dict of texrelief's modules (so a cache added later
    is covered without being listed here)."""
    import sys

    def on_cuda(key) -> bool:  # a CUDA device, or a device's name within a tuple key (a bare "cuda"
        # key is a table's, not a cache's)
        if isinstance(key, torch.device):
            return key.type == "cuda"
        return isinstance(key, tuple) and any(
            (isinstance(x, torch.device) and x.type == "cuda") or (isinstance(x, str) and x.startswith("cuda"))
            for x in key)
    for name, module in list(sys.modules.items()):
        if name != "texrelief" and not name.startswith("texrelief."):
            continue
        for cache in [v for k, v in vars(module).items() if isinstance(v, dict) and not k.startswith("__")]:
            for key in [k for k in cache if on_cuda(k)]:
                del cache[key]


@contextlib.contextmanager
def fake_cuda(free: int = 40 << 30, total: int = 80 << 30):
    """Within this block ``cuda`` is an emulated GPU with ``free`` of ``total`` bytes free (not on
    a machine with a real one: the two would meet in texrelief's per-device caches)."""
    if torch.cuda.is_available():
        raise RuntimeError("fake_cuda: this machine has a CUDA device; use it instead")
    syncs.clear()
    kernels.clear()
    _forget_cuda_caches()
    patches = {"is_available": lambda: True, "synchronize": lambda *a, **k: None,
               "mem_get_info": lambda *a, **k: (free, total), "memory_reserved": lambda *a, **k: 0,
               "memory_allocated": lambda *a, **k: 0, "current_device": lambda: 0, "device_count": lambda: 1,
               "get_device_name": lambda *a, **k: "emulated CUDA (tests/fake_cuda.py)"}
    with contextlib.ExitStack() as stack:
        for name, fn in patches.items():
            stack.enter_context(mock.patch(f"torch.cuda.{name}", fn))
        stack.callback(_forget_cuda_caches)
        stack.enter_context(_Functions())
        stack.enter_context(_Ops())
        yield
