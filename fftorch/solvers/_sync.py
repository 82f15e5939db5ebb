"""Counting the ATen operations of a solve, and those that force a host-device synchronisation.

On a GPU, an operation whose result the host must read (a tensor's value as a Python number, the
shape of a ``nonzero``, a copy to the CPU) waits for every kernel queued before it. A solver loop
with one such wait per line-search round or per compaction spends its time waiting, not computing.
:class:`OpCounter` counts them on the CPU, where the same operations are dispatched, so that a test
can bound them without a GPU (issue 13's "GPU-ready by construction, checked on CPU").

    with OpCounter() as c:
        fftorch.solve(graph, "lbfgs", "random", seeds=range(8), backend="torch")
    c.syncs      # Counter of the syncing ops by name
    c.ops        # every ATen op dispatched
    c.bytes      # bytes of their tensor inputs and outputs (an estimate of the memory traffic)
"""

from __future__ import annotations

from collections import Counter

import torch
from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["OpCounter", "SYNC_OPS"]

#: ATen ops that make the host wait for the device: reading a value (``.item()``, ``.tolist()``,
#: ``bool(tensor)``), a result whose shape depends on the data (``nonzero``, ``masked_select``,
#: boolean-mask indexing, ``unique``), and a copy to the CPU.
SYNC_OPS = frozenset(
    {
        "aten._local_scalar_dense",
        "aten.nonzero",
        "aten.nonzero_static",
        "aten.masked_select",
        "aten.unique",
        "aten._unique2",
        "aten.unique_consecutive",
    }
)


#: Ops that make a view (no data moves): their bytes are not counted.
VIEW_OPS = frozenset(
    f"aten.{n}"
    for n in ("select", "slice", "view", "_unsafe_view", "permute", "expand", "as_strided", "t", "transpose", "unsqueeze",
              "squeeze", "alias", "detach", "lift_fresh", "unbind", "split", "chunk", "narrow", "diagonal", "_reshape_alias",
              "reshape", "unfold", "view_as_real", "view_as_complex", "_conj", "conj", "resolve_conj", "resolve_neg")
)


def _nbytes(obj) -> int:
    """Bytes of the tensors in ``obj`` (a tensor, or a tuple/list of them and other things); a
    sparse tensor counts its stored values and indices."""
    if isinstance(obj, torch.Tensor):
        if obj.layout == torch.sparse_csr:
            return sum(t.numel() * t.element_size() for t in (obj.values(), obj.crow_indices(), obj.col_indices()))
        if obj.is_sparse:
            return obj._values().numel() * obj.element_size() + obj._indices().numel() * 8
        return obj.numel() * obj.element_size()
    if isinstance(obj, (tuple, list)):
        return sum(_nbytes(o) for o in obj)
    return 0


def _name(func) -> str:
    return f"aten.{func._schema.name.split('::', 1)[-1]}"


def _is_sync(name: str, args, kwargs) -> bool:
    if name in SYNC_OPS:
        return True
    if name in ("aten.index", "aten.index_put_", "aten.index_put") and len(args) > 1:
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or ()))
    if name == "aten._to_copy":  # .cpu(), .to("cpu") of a device tensor
        dev = kwargs.get("device")
        return dev is not None and torch.device(dev).type == "cpu" and args[0].device.type != "cpu"
    if name == "aten.copy_":  # cpu_tensor.copy_(device_tensor)
        return args[0].device.type == "cpu" and isinstance(args[1], torch.Tensor) and args[1].device.type != "cpu"
    return False


class OpCounter(TorchDispatchMode):
    """A dispatch mode that counts every ATen op (``ops``) and the syncing ones (``syncs``).

    On the CPU a "copy to the CPU" is not a sync, so only the device-independent kinds are seen
    there: values read, data-dependent shapes, boolean masks. That is what a GPU run would add.
    """

    def __init__(self):
        super().__init__()
        self.ops: Counter = Counter()
        self.syncs: Counter = Counter()
        self.bytes = 0  # bytes of every op's tensor inputs and outputs, views left out (an in-place indexed write: its values and indices): an estimate of memory traffic

    #: Tensor methods that read to the host without an ATen op on the CPU (``tolist`` reads the
    #: memory directly; ``cpu`` and ``numpy`` are no-ops there): counted where they are called.
    HOST_METHODS = ("tolist", "cpu", "numpy")

    def __enter__(self):
        self._saved = {name: getattr(torch.Tensor, name) for name in self.HOST_METHODS}
        for name, method in self._saved.items():
            setattr(torch.Tensor, name, self._counting(name, method))
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            for name, method in self._saved.items():
                setattr(torch.Tensor, name, method)

    def _counting(self, name, method):
        syncs = self.syncs

        def counted(tensor, *args, **kwargs):
            syncs[f"Tensor.{name}"] += 1
            return method(tensor, *args, **kwargs)

        return counted

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = _name(func)
        self.ops[name] += 1
        if _is_sync(name, args, kwargs):
            self.syncs[name] += 1
        out = func(*args, **kwargs)
        if name in ("aten.index_put_", "aten._index_put_impl_"):  # writes the values' elements only
            self.bytes += 2 * _nbytes(args[2]) + _nbytes(args[1])
        elif name not in VIEW_OPS:
            self.bytes += _nbytes(args) + _nbytes(tuple(kwargs.values())) + _nbytes(out)
        return out

    @property
    def n_ops(self) -> int:
        return sum(self.ops.values())

    @property
    def n_syncs(self) -> int:
        return sum(self.syncs.values())
