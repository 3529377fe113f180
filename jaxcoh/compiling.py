"""XLA options of every program jaxcoh compiles (``jaxcoh.compiling.jit``).

The step is a few thousand XLA ops of small fusions inside loops and conditionals,
so compiling it, not running it, is what a short run or a fit waits for on a CPU.
XLA's newer CPU fusion emitters (``xla_cpu_use_fusion_emitters``, on by default in
jaxlib 0.10) spend about twice as long on these small fusions as the classic
emitters, for the same run time (``benchmarks/compile.py``; 2-core CPU, one sphere:
step 6.0 -> 2.8 s at XLA level 0, its forward-mode rollout 11.1 -> 4.6 s; 300
spheres at the default level 10.1 -> 7.9 s, 8.4 vs 8.2 ms a step). Numerics are
those of the same XLA ops (no fast-math). The option only concerns the CPU backend;
other backends ignore it.

``xla_cpu_experimental_ynn_fusion_type = ""`` keeps XLA:CPU from handing reductions
to YNNPACK. jaxlib 0.10 does so by default for every ``jnp.sum(a * b, axis=-1)``
over the 2 or 3 components of a vector, and each becomes a separate kernel that
breaks the fusion around it: a dot product and a norm over 5236 2-D vectors took
54 us instead of 6 us. Without them the step runs 1.1-1.7x faster (side by side,
ms a step: 2-D N = 1e3 0.81 -> 0.74, 2-D N = 1e4 17.2 -> 11.5, 3-D N = 1e4
40.0 -> 24.0; faster at XLA level 0 too; benchmarks/README.md) and compiles in the
same time. jax-md's soft-sphere step changes by 0.94-1.6x; the throughput benchmark
compiles it both ways and compares with the faster.

``jit(fn, **options)`` is ``jax.jit`` with :data:`COMPILER_OPTIONS` (plus
``options``); the host drivers, ensembles and calibration compile through it. A
step you ``jax.jit`` yourself gets XLA's defaults unless you pass
``compiler_options=jaxcoh.compiling.COMPILER_OPTIONS``.
"""

from __future__ import annotations

import jax

#: Compiler options of jaxcoh's programs (see the module docstring).
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False,
                    "xla_cpu_experimental_ynn_fusion_type": ""}


def options(**extra) -> dict:
    """:data:`COMPILER_OPTIONS` updated with ``extra``."""
    return {**COMPILER_OPTIONS, **extra}


def jit(fn, compiler_options: dict | None = None, **kw):
    """``jax.jit(fn)`` compiled with :data:`COMPILER_OPTIONS` (and ``compiler_options``)."""
    return jax.jit(fn, compiler_options=options(**(compiler_options or {})), **kw)
