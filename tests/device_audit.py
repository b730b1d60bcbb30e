"""The tensor-creation audit: which tensors a forward makes off its input's device.

On a GPU a factory call without ``device=`` (``torch.arange(n)``, ``torch.zeros(...)``,
``torch.tensor(list)``) makes a tensor on the *default* device, the CPU, and so does
``.cpu()``; the first op that meets such a tensor with the input's CUDA tensors raises
("Expected all tensors to be on the same device"). On a CPU-only machine both devices are the
CPU and nothing raises, so the defect hides. The meta device makes the foreign device visible
without a GPU: under :class:`DeviceAudit` (a ``TorchFunctionMode``) every factory call is seen
with the device it names, and one that names none is given the device a GPU forward would
give it, the default device, rewritten to ``meta`` for the check (the call then runs for real
on the input's device, so the forward goes on and every defect of one forward is listed, not
only the first). ``.cpu()``/``.to("cpu")``/``torch.from_numpy`` results are host tensors too.

Host tensors are tracked through the ops made of them alone (host-side bookkeeping is fine:
``tolist`` of a host tensor is free), and the audit records a *creation* (a factory call that
names no device: the tensor lands on another device than the input's) and a *meeting* (a
host tensor with elements meets a device tensor in one op, as the CUDA forward would crash;
0-dim host tensors are Python scalars to CUDA, and indexing a device tensor with host indices
works on CUDA, so neither counts). A factory call that names ``device="cpu"`` as a string is a
deliberate host tensor: not a creation, but tracked for meetings.

What it cannot see: a ``torch.device("cpu")`` object passed as ``device=`` (indistinguishable
from ``x.device`` on a CPU run), and ops the C++ side runs without a Python call.
"""

from __future__ import annotations

import dataclasses
import linecache
import sys
from typing import Any, Callable

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

#: the factory functions: each makes a tensor on ``device=`` or else on the default device
FACTORIES = frozenset(
    {
        "arange", "zeros", "ones", "full", "empty", "tensor", "as_tensor", "randn", "rand", "randint",
        "randperm", "linspace", "logspace", "eye", "empty_strided", "scalar_tensor", "tril_indices",
        "triu_indices", "normal", "bernoulli", "sparse_coo_tensor",
    }
)
#: functions whose result is a host tensor whatever they are given
TO_HOST = frozenset({"cpu", "from_numpy"})
#: ops that take host index tensors into a device tensor (CUDA copies the indices over)
INDEXING = frozenset({"__getitem__", "__setitem__", "index_put_", "index_put"})
#: ops that move or read: never a meeting
MOVES = frozenset({"to", "cpu", "cuda", "copy_", "tolist", "item", "numpy", "__bool__", "__len__", "__repr__",
                   "__format__", "__index__", "__int__", "__float__", "size", "dim", "numel", "element_size"})
#: ops that read only the other tensor's shape (``expand_as``) or make it on self's device
SHAPE_ONLY = frozenset({"expand_as", "view_as", "reshape_as"})
_HOST = "_device_audit_host"  # attribute naming where a host tensor came from


@dataclasses.dataclass(frozen=True)
class Finding:
    kind: str  # "creation" (a factory call naming no device) or "meeting" (host meets device)
    op: str
    where: str  # the innermost team_vla source line

    def __str__(self) -> str:
        return f"{self.kind}: {self.op} at {self.where}"


def _where() -> str:
    frame = sys._getframe(2)
    while frame is not None:
        name = frame.f_code.co_filename
        if "team_vla" in name and "device_audit" not in name:
            line = linecache.getline(name, frame.f_lineno).strip()
            return f"{name.split('src/')[-1]}:{frame.f_lineno} {line}"
        frame = frame.f_back
    return "outside team_vla"


def _name(func: Callable) -> str:
    return getattr(func, "__name__", str(func))


def _tensors(args: Any, kwargs: Any) -> list[torch.Tensor]:
    leaves, _ = tree_flatten((args, kwargs))
    return [x for x in leaves if isinstance(x, torch.Tensor)]


def _is_host(t: torch.Tensor) -> bool:
    return getattr(t, _HOST, None) is not None


def _mark(out: Any, origin: str) -> None:
    for t in _tensors(out, {}):
        try:
            setattr(t, _HOST, origin)
        except (AttributeError, RuntimeError):
            pass


_META = torch.device("meta")
_CPU = torch.device("cpu")
_DEVICE_PROPERTY = torch.Tensor.device  # its getter reaches the mode as device.__get__


def _names_meta(x: Any) -> bool:
    return (isinstance(x, torch.device) and x.type == "meta") or x == "meta"


def _unspoof(x: Any) -> Any:
    """The stand-in device back to the real one the tensors live on."""
    return _CPU if isinstance(x, (torch.device, str)) and _names_meta(x) else x


def _device_arg(name: str, args: tuple, kwargs: dict) -> tuple[bool, Any]:
    """(named, device) of a factory or ``to`` call: the device it names, if it names one."""
    if "device" in kwargs:
        return kwargs["device"] is not None, kwargs["device"]
    if name == "to":
        for a in args[1:]:
            if isinstance(a, (str, torch.device)):
                return True, a
            if isinstance(a, torch.Tensor):
                return True, "host" if _is_host(a) else _META
    return False, None


class DeviceAudit(TorchFunctionMode):
    """Record, during the block, every tensor made on or moved to another device than the input's.

    Inside the block the input's device reads as ``meta``: ``x.device`` of every tensor that
    lives on it (the parameters, whatever comes from them, the inputs once moved) says
    ``meta``, and a call that names ``meta`` runs on the real device. A tensor that names no
    device, or names the CPU, or is moved there, is a host tensor. So the code's own device
    logic (``if x.device != dev: x = x.to(dev)``) takes the path it takes on a GPU.
    ``findings`` lists the creations and meetings (see the module docstring);
    ``factory_calls`` counts every factory call by name and the device it named, ``moves``
    every ``.to``/``.cpu``/``from_numpy`` by where it went: the evidence that the audit saw the
    forward's tensor creation at all.
    """

    def __init__(self) -> None:
        super().__init__()
        self.findings: list[Finding] = []
        self.factory_calls: dict[tuple[str, str], int] = {}
        self.moves: dict[tuple[str, str], int] = {}  # .to(device) / .cpu() / from_numpy, by where to

    def host(self, *tensors: torch.Tensor) -> None:
        """Mark tensors as made on the host (a forward's inputs, as the processor makes them)."""
        _mark(tensors, "input")

    def __torch_function__(self, func: Callable, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if getattr(func, "__self__", None) is _DEVICE_PROPERTY:
            return _CPU if _is_host(args[0]) else _META
        name = _name(func)
        named, device = _device_arg(name, args, kwargs)
        if named:
            kwargs = {k: _unspoof(v) for k, v in kwargs.items()}
            args = tuple(_unspoof(a) for a in args)
        out = func(*args, **kwargs)
        on_device = named and device != "host" and _names_meta(device)
        if name in FACTORIES and not (name == "normal" and args and isinstance(args[0], torch.Tensor)):
            label = "no device (the default: CPU)" if not named else ("input's device" if on_device else str(device))
            self.factory_calls[(name, label)] = self.factory_calls.get((name, label), 0) + 1
            if not on_device:
                where = _where()
                if where != "outside team_vla":
                    self.findings.append(Finding("creation", f"torch.{name}, {label}", where))
                _mark(out, f"torch.{name}")
            return out
        if name in TO_HOST or name == "to" and named:
            where = "input's device" if on_device else "host"
            self.moves[(name, where)] = self.moves.get((name, where), 0) + 1
        if name in TO_HOST or (name == "to" and named and not on_device):
            _mark(out, name)
            return out
        if name == "to" and on_device:  # brought over to the input's device (a new object: the host mark stays behind)
            return out.view_as(out) if isinstance(out, torch.Tensor) and _is_host(out) else out
        tensors = _tensors(args, kwargs)
        host = [t for t in tensors if _is_host(t)]
        if not host:
            return out
        device_side = [t for t in tensors if not _is_host(t)]
        if not device_side or name in SHAPE_ONLY and _is_host(args[0]):
            _mark(out, name)  # host-side bookkeeping
            return out
        if name in MOVES:
            return out
        indexed_device = name in INDEXING and isinstance(args[0], torch.Tensor) and not _is_host(args[0])
        if not indexed_device and any(t.dim() > 0 for t in host):
            where = _where()
            if where != "outside team_vla":
                origins = sorted({getattr(t, _HOST) for t in host})
                self.findings.append(Finding("meeting", f"{name}: a host tensor ({', '.join(origins)}) meets the input's device", where))
        return out


def audit(run: Callable[[DeviceAudit], Any]) -> DeviceAudit:
    """Run ``run(mode)`` under a fresh :class:`DeviceAudit` and return it (findings, counts)."""
    mode = DeviceAudit()
    with mode:
        run(mode)
    return mode
