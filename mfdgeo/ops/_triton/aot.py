"""Ahead-of-time compile of every Triton kernel for GPU targets, with no GPU.

A kernel that only Triton's interpreter accepts (the interpreter runs Python
on NumPy arrays and is lenient about types, shapes and control flow) fails
here, in the compiler the GPU would run. Each op module lists its kernels'
specialisations in ``AOT_KERNELS``; ``python -m mfdgeo.cli.compile_triton``
(:func:`main`) compiles them all to cubin for sm_80 and sm_90, and each
kernel once more as Triton specialises it at run time when its integer
arguments are 1 (they become constants, on which e.g. ``.to()`` does not
exist: a single-channel image, a one-row image, one source view). It must
run without TRITON_INTERPRET, which turns kernels into interpreted functions.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass, field

CAPABILITIES = (80, 90)  # A100, H100


@dataclass(frozen=True)
class AotKernel:
    """One specialisation of a kernel: its argument types (Triton's
    signature strings, "*fp32", "i32", "fp64", ...), constexpr values and the
    compile options its launches use (e.g. enable_fp_fusion=False)."""

    name: str
    fn: object  # the @triton.jit function
    signature: dict
    constexprs: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)


def kernels(ops=None) -> list[AotKernel]:
    """The specialisations of the kernels of ``ops`` (default: every op)."""
    from . import OP_MODULES, op_module

    return [k for op in ops or OP_MODULES for k in op_module(op).AOT_KERNELS]


def with_integers_one(kernel: AotKernel) -> AotKernel:
    """``kernel`` with every integer argument 1: the constants Triton makes of them."""
    integers = {name for name, kind in kernel.signature.items() if kind[0] in "iu"}
    return dataclasses.replace(
        kernel,
        name=f"{kernel.name}[integers=1]",
        signature={n: t for n, t in kernel.signature.items() if n not in integers},
        constexprs={**kernel.constexprs, **dict.fromkeys(integers, 1)},
    )


def checks(ops=None) -> list[AotKernel]:
    """What :func:`main` compiles: every specialisation of ``ops``, then the
    first of each kernel with its integer arguments 1."""
    found = kernels(ops)
    firsts = {k.fn: k for k in reversed(found)}  # each kernel's first specialisation
    return found + [with_integers_one(k) for k in firsts.values()][::-1]


def compile_kernel(kernel: AotKernel, capability: int):
    from triton import compile as triton_compile
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    signature = dict(kernel.signature)
    signature.update({name: "constexpr" for name in kernel.constexprs})
    source = ASTSource(fn=kernel.fn, signature=signature, constexprs=dict(kernel.constexprs))
    target = GPUTarget("cuda", capability, 32)
    return triton_compile(source, target=target, options=dict(kernel.options) or None)


def _compile_error(error: Exception) -> str:
    """Where and what: Triton's CompilationError says "at line:col:", the
    source and a caret; inside a jitted helper the error is its cause's."""
    where = (str(error).strip().splitlines() or [""])[0]
    while error.__cause__ is not None:
        error = error.__cause__
    lines = str(error).strip().splitlines() or [repr(error)]
    return f"{where} {lines[-1]}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capability", type=int, action="append", help="default: 80 and 90")
    parser.add_argument("--op", action="append", help="an op's kernels only (default: all)")
    args = parser.parse_args(argv)
    from . import OP_MODULES, interpreting

    unknown = sorted(set(args.op or ()) - set(OP_MODULES))
    if unknown:
        print(
            f"aot: argument --op must be one of {OP_MODULES}, got {unknown[0]!r}", file=sys.stderr
        )
        return 2
    if interpreting():
        print(
            "aot: unset TRITON_INTERPRET: interpreted kernels cannot be compiled", file=sys.stderr
        )
        return 2
    failures = 0
    for kernel in checks(args.op):
        for capability in args.capability or CAPABILITIES:
            start = time.perf_counter()
            try:
                compiled = compile_kernel(kernel, capability)
            except Exception as error:  # report every kernel, then fail
                failures += 1
                print(f"FAIL {kernel.name} sm_{capability}: {_compile_error(error)}")
                continue
            size = len(compiled.asm["cubin"])
            seconds = time.perf_counter() - start
            print(f"ok   {kernel.name} sm_{capability}: cubin {size} bytes, {seconds:.1f} s")
    return 1 if failures else 0
