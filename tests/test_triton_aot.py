"""Every Triton kernel compiled ahead of time for sm_80 and sm_90 with no GPU
(mfdgeo.cli.compile_triton), so that a kernel only Triton's interpreter accepts
fails here; and a kernel of that kind, to show that the compile catches it."""

import os
import subprocess
import sys
import textwrap

from mfdgeo.ops._triton import OP_MODULES, aot

CAPABILITIES = (80, 90)


def compile_env():
    env = dict(os.environ)
    env.pop("TRITON_INTERPRET", None)  # interpreted kernels cannot be compiled
    return env


def run_python(*args, code=None, cache=None):
    argv = [sys.executable, *(["-c", code] if code else []), *args]
    env = compile_env() if cache is None else {**compile_env(), "TRITON_CACHE_DIR": str(cache)}
    return subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)


def test_every_kernel_compiles_for_sm80_and_sm90(tmp_path):
    """Every specialisation of every op's kernels and each kernel with its
    integer arguments 1 (as Triton specialises them at run time), in one
    process (the import of torch and Triton once), with an empty cache so that
    nothing is taken from an earlier compile."""
    names = [k.name for k in aot.checks()]
    assert all(aot.kernels([op]) for op in OP_MODULES), "an op lists no kernel to compile"
    assert sum(name.endswith("[integers=1]") for name in names) == len(
        {k.fn for k in aot.kernels()}
    ), "every kernel is also compiled with its integer arguments 1"
    result = run_python("-m", "mfdgeo.cli.compile_triton", cache=tmp_path / "cache")
    assert result.returncode == 0, result.stdout + result.stderr
    compiled = [line.split()[1:3] for line in result.stdout.splitlines() if line.startswith("ok")]
    expected = [[name, f"sm_{cc}:"] for name in names for cc in CAPABILITIES]
    assert compiled == expected, result.stdout


BROKEN = textwrap.dedent(
    """
    import os, sys, torch, triton, triton.language as tl
    from mfdgeo.ops._triton.aot import AotKernel, compile_kernel

    @triton.jit
    def grows(x, n):  # the loop turns a scalar into a block: the compiler refuses it
        total = 0.0
        for i in range(n):
            total += tl.load(x + i * 16 + tl.arange(0, 16))
        tl.store(x + tl.arange(0, 16), total)

    if os.environ.get("TRITON_INTERPRET") == "1":
        x = torch.ones(32)
        grows[(1,)](x, 2)
        print("interpreted", x.sum().item())
    else:
        try:
            compile_kernel(AotKernel("grows", grows, {"x": "*fp32", "n": "i32"}), 90)
        except Exception as error:
            print("rejected", type(error).__name__)
            sys.exit(0)
        print("compiled")
    """
)


def test_the_compile_rejects_a_kernel_only_the_interpreter_runs(tmp_path):
    script = tmp_path / "grows.py"  # Triton reads a kernel's source from its file
    script.write_text(BROKEN)
    interpreted = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        env={**compile_env(), "TRITON_INTERPRET": "1"},
        timeout=300,
    )
    assert interpreted.stdout.split() == ["interpreted", "48.0"], interpreted.stderr
    compiled = run_python(str(script))
    assert compiled.stdout.split()[:1] == ["rejected"], compiled.stdout + compiled.stderr


def test_the_compile_refuses_to_run_under_the_interpreter():
    result = subprocess.run(
        [sys.executable, "-m", "mfdgeo.cli.compile_triton", "--op", "cost_volume"],
        capture_output=True,
        text=True,
        env={**compile_env(), "TRITON_INTERPRET": "1"},
        timeout=300,
    )
    assert result.returncode == 2 and "unset TRITON_INTERPRET" in result.stderr
