"""A stand-in accelerator for CPU-only device-propagation tests (tests/test_device_propagation.py).

Tensors "on the accelerator" are :class:`OnProbe` wrappers that report ``device=meta`` and carry a real CPU
tensor inside, so every value-dependent step (``.item()``, boolean masks, least squares) runs with real
numbers. While :class:`ProbeDevice` is active it is the device: a factory call or a copy naming
``device=meta`` gives an :class:`OnProbe` tensor, ``.cpu()`` gives the plain values back, and an op that
mixes an :class:`OnProbe` tensor with a plain CPU tensor of one or more dimensions (what CUDA refuses: a
tensor made without ``device=``, a NumPy round trip) raises :class:`DeviceMismatch`. A 0-dim CPU tensor
is allowed, as CUDA allows it; so are host-to-device and device-to-host ``copy_``. A random op on the
probe device with a CPU generator raises, as CUDA does.

PyTorch's own FakeTensorMode cannot stand in here: on a CPU-only build the backward of a fake ``cuda``
tensor aborts the process ("PyTorch is not linked with support for cuda devices", a C++ exception no test
can catch), and fake or ``meta`` tensors carry no values (``.item()``, boolean masks and the least-squares
alignment need them).
"""

from __future__ import annotations

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode, return_and_correct_aliasing
from torch.utils._pytree import tree_flatten, tree_map

PROBE = torch.device("meta")
_COPIES = {torch.ops.aten.copy_.default, torch.ops.aten._to_copy.default, torch.ops.aten.to.dtype_layout}


class DeviceMismatch(RuntimeError):
    """An op received a CPU tensor where the probe device's tensors are (CUDA would refuse or copy)."""


class OnProbe(torch.Tensor):
    """A tensor on the probe device: reports ``device=meta`` and holds its values in ``elem`` (CPU)."""

    elem: torch.Tensor

    @staticmethod
    def __new__(cls, elem: torch.Tensor) -> OnProbe:
        out = torch.Tensor._make_wrapper_subclass(
            cls,
            elem.shape,
            strides=elem.stride(),
            storage_offset=elem.storage_offset(),
            dtype=elem.dtype,
            layout=elem.layout,
            device=PROBE,
            requires_grad=elem.requires_grad,
        )
        out.elem = elem
        return out

    def __repr__(self) -> str:
        return f"OnProbe({self.elem!r})"

    def __tensor_flatten__(self):
        return ["elem"], None

    @staticmethod
    def __tensor_unflatten__(inner, meta, outer_size, outer_stride):
        return OnProbe(inner["elem"])

    __torch_function__ = torch._C._disabled_torch_function_impl

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        return _dispatch(func, args, kwargs or {})


def _is_probe_device(device) -> bool:
    return device is not None and torch.device(device).type == PROBE.type


def _dispatch(func, args, kwargs):
    flat, _ = tree_flatten((args, kwargs))
    on_probe = any(isinstance(t, OnProbe) for t in flat)
    to_probe = _is_probe_device(kwargs.get("device"))
    if func in _COPIES:
        to_probe = to_probe or (on_probe and "device" not in kwargs)
    elif on_probe or to_probe:
        _check_no_host_tensors(func, flat)
        generator = kwargs.get("generator")
        if generator is not None and not _is_probe_device(generator.device):
            raise DeviceMismatch(f"{func}: a {generator.device} generator for a tensor on the probe device")
    if to_probe and "device" in kwargs:
        kwargs = {**kwargs, "device": torch.device("cpu")}
    plain_args, plain_kwargs = tree_map(_unwrap, (args, kwargs))
    out = func(*plain_args, **plain_kwargs)
    if func is torch.ops.aten.copy_.default:
        return args[0]
    if to_probe or (on_probe and func not in _COPIES):
        if torch.is_inference_mode_enabled():
            # No autograd and no version counters to correct (which inference tensors refuse): an op that
            # writes an argument returns that (already updated) argument, any other op a new wrapper;
            # A view shares its base's kind (a view of a normal tensor is no inference tensor).
            written = _written_argument(func, args, kwargs)
            if written is not None:
                return written
            base = args[0] if args and isinstance(args[0], OnProbe) else None
            is_view = any(r.alias_info is not None for r in func._schema.returns)
            with torch.inference_mode(not (is_view and base is not None and not base.is_inference())):
                return tree_map(_wrap, out)
        return return_and_correct_aliasing(func, args, kwargs, tree_map(_wrap, out))
    return out


def _wrap(x):
    return OnProbe(x) if isinstance(x, torch.Tensor) else x


def _written_argument(func, args, kwargs):
    for i, arg in enumerate(func._schema.arguments):
        if arg.alias_info is not None and arg.alias_info.is_write:
            return args[i] if i < len(args) else kwargs[arg.name]
    return None


def _unwrap(x):
    return x.elem if isinstance(x, OnProbe) else x


def _check_no_host_tensors(func, flat) -> None:
    for t in flat:
        if isinstance(t, torch.Tensor) and not isinstance(t, OnProbe) and t.dim() > 0:
            raise DeviceMismatch(
                f"{func}: a {t.device} tensor of shape {tuple(t.shape)} among tensors on the probe device"
            )


class _ProbeDispatch(TorchDispatchMode):
    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        return _dispatch(func, args, kwargs or {})


class _ProbeConstructors(TorchFunctionMode):
    """``torch.tensor``/``as_tensor``/``Tensor.new_tensor`` on the probe device: built in C++ below the
    dispatcher's Python modes, so they are built on the CPU here and moved; ``tolist`` reads the values."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in (torch.tensor, torch.as_tensor, torch.Tensor.new_tensor):
            device = kwargs.get("device")
            if device is None and func is torch.Tensor.new_tensor:
                device = args[0].device
            if _is_probe_device(device):
                if func is torch.Tensor.new_tensor:
                    func, args = torch.Tensor.new_tensor, (_unwrap(args[0]), *args[1:])
                out = func(*args, **{**kwargs, "device": torch.device("cpu")})
                return OnProbe(out)
        if func is torch.Tensor.tolist and isinstance(args[0], OnProbe):
            return args[0].elem.tolist()  # a device-to-host read, as on CUDA
        return func(*args, **kwargs)


class ProbeDevice:
    """While active, ``device=meta`` means the probe device (see the module docstring)."""

    def __enter__(self) -> ProbeDevice:
        self._modes = [_ProbeConstructors(), _ProbeDispatch()]
        for mode in self._modes:
            mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        for mode in reversed(self._modes):
            mode.__exit__(*exc)


def to_probe(x):
    """Tensors, a module or a (nested) container moved to the probe device (in :class:`ProbeDevice`)."""
    if isinstance(x, torch.nn.Module):
        return x.to(PROBE)
    return tree_map(lambda t: t.to(PROBE) if isinstance(t, torch.Tensor) else t, x)


def on_probe(x) -> bool:
    """Whether every tensor in a (nested) output is on the probe device."""
    flat, _ = tree_flatten(x)
    tensors = [t for t in flat if isinstance(t, torch.Tensor)]
    return bool(tensors) and all(isinstance(t, OnProbe) for t in tensors)
