"""Checked calls into the kernels, made from ``signatures.KERNELS``.

``checked(kernel, suffix, fn)`` returns a Python function that takes the kernel's arguments by
name (``signatures.Kernel.args``, then its ``extra`` sizes), checks them and calls the C
function ``fn``. For every array argument it requires a ``torch.Tensor`` of an accepted dtype,
on the CPU, of exactly the table's shape (evaluated from the sizes), contiguous, and not needing
a gradient (``torch.is_grad_enabled() and t.requires_grad``: the kernels compute no gradients);
optional arrays may be None (a null pointer). Sizes must be ints and satisfy the kernel's
``requires``. Any failure raises TypeError (a wrong type or dtype) or ValueError (the rest) naming
the symbol, the argument and the sizes, before C runs. The tensors are the function's own
arguments, so each stays referenced until the kernel returns: no pointer outlives its tensor.

The function is generated as straight-line code (one condition per argument, the message built
only on failure): the checks run on every call of every kernel, several dozen arrays a
Gauss-Newton step.
"""
from __future__ import annotations

import torch

from torchtrack.kernels.signatures import DTYPES, Arg, Kernel


def _sizes_text(sizes: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in sizes.items())


def _bad_size(symbol: str, sizes: dict) -> None:
    for name, v in sizes.items():
        if type(v) is not int:
            raise TypeError(f"{symbol}: size {name} must be an int, got {type(v).__name__}")


def _bad_condition(symbol: str, condition: str, sizes: dict) -> None:
    raise ValueError(f"{symbol}: {condition} does not hold (sizes {_sizes_text(sizes)})")


def _bad_array(symbol: str, arg: Arg, dtypes: tuple, v, shape: tuple, sizes: dict, quiet: bool = False) -> None:
    """Raise the error for the first check that array ``v`` (argument ``arg``) fails; with
    ``quiet``, return where it passes them all."""
    where = f"{symbol}: {arg.name}"
    if v is None:
        if arg.optional and quiet:
            return
        raise ValueError(f"{where} is required")
    if not isinstance(v, torch.Tensor):
        raise TypeError(f"{where} must be a torch.Tensor, got {type(v).__name__}")
    if v.dtype not in dtypes:
        raise TypeError(f"{where} is {v.dtype}, expected {' or '.join(map(str, dtypes))}")
    if not v.is_cpu:
        raise ValueError(f"{where} is on {v.device}, the kernels take CPU tensors")
    if v.shape != shape:
        raise ValueError(f"{where} has shape {tuple(v.shape)}, expected {shape} = ({', '.join(map(str, arg.shape))}) "
                         f"(sizes {_sizes_text(sizes)})")
    if not v.is_contiguous():
        raise ValueError(f"{where} is not contiguous")
    if not (torch.is_grad_enabled() and v.requires_grad) and quiet:
        return
    raise ValueError(f"{where} needs a gradient, which the kernel cannot give (the caller's kernels.usable should "
                     "have chosen the reference)")


def _bad_scalar(symbol: str, arg: Arg, v) -> None:
    raise TypeError(f"{symbol}: {arg.name} must be a float, got {type(v).__name__}")


def checked(kernel: Kernel, suffix: str, fn) -> callable:
    """The checked call of ``fn``, the C function of ``kernel`` for ``suffix`` (module docstring)."""
    symbol = kernel.symbol(suffix)
    scope = dict(_fn=fn, _symbol=symbol, _grad_enabled=torch.is_grad_enabled,
                 _bad_size=_bad_size, _bad_condition=_bad_condition, _bad_array=_bad_array, _bad_scalar=_bad_scalar,
                 _real=(int, float))
    sizes = kernel.sizes
    sizes_dict = "{" + ", ".join(f"{n!r}: {n}" for n in sizes) + "}"
    lines = [f"def call({', '.join(a.name for a in kernel.args)}{''.join(', ' + n for n in kernel.extra)}):"]
    if sizes:
        lines.append(f"    if {' or '.join(f'type({n}) is not int' for n in sizes)}:")
        lines.append(f"        _bad_size(_symbol, {sizes_dict})")
    for r in kernel.requires:
        lines.append(f"    if not ({r}):")
        lines.append(f"        _bad_condition(_symbol, {r!r}, {sizes_dict})")
    lines.append("    grad = _grad_enabled()")
    c_args, checks, arrays = [], [], []
    for i, a in enumerate(kernel.args):
        x = a.name
        if not a.is_array:
            if a.kind == "f64":
                lines.append(f"    if not isinstance({x}, _real):")
                lines.append(f"        _bad_scalar(_symbol, _arg{i}, {x})")
                c_args.append(f"float({x})")
            else:
                c_args.append(x)
            continue
        dtypes = DTYPES[a.element(suffix)]
        scope[f"_arg{i}"], scope[f"_dtypes{i}"] = a, dtypes
        for j, d in enumerate(dtypes):
            scope[f"_dtype{i}_{j}"] = d
        dtype_ok = " or ".join(f"{x}.dtype is _dtype{i}_{j}" for j in range(len(dtypes)))
        shape = "(" + "".join(f"{d}, " for d in a.shape) + ")"
        bad = (f"not ({dtype_ok}) or not {x}.is_cpu or {x}.shape != {shape} or not {x}.is_contiguous() "
               f"or (grad and {x}.requires_grad)")
        checks.append(f"        if {f'{x} is not None and ({bad})' if a.optional else bad}:")
        checks.append(f"            _bad_array(_symbol, _arg{i}, _dtypes{i}, {x}, {shape}, {sizes_dict})")
        arrays.append((i, x, shape))
        c_args.append(f"None if {x} is None else {x}.data_ptr()" if a.optional else f"{x}.data_ptr()")
    # a value without a tensor's attributes (AttributeError) is diagnosed argument by argument
    lines += ["    try:"] + checks + ["    except AttributeError:"]
    lines += [f"        _bad_array(_symbol, _arg{i}, _dtypes{i}, {x}, {shape}, {sizes_dict}, quiet=True)"
              for i, x, shape in arrays]
    lines += ["        raise", f"    _fn({', '.join(c_args)})"]
    source = "\n".join(lines) + "\n"
    exec(source, scope)
    call = scope["call"]
    call.source = source                                           # what runs, for reading
    call.__name__ = call.__qualname__ = symbol
    call.__doc__ = f"{kernel.c_signature(suffix)}, checked (torchtrack.kernels.calls)"
    return call
