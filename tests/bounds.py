"""Where the tests' float32 tolerances come from: the arithmetic, not the CPU they first ran on.

Two float32 runs of the same function that differ only in the order of their sums (another
batch size, padding to a bucket, a masked instead of an unmasked attention kernel, another GEMM
blocking, a compiled graph's fused kernels, another CPU's SIMD width or a native-bf16 CPU's other
kernels) differ by rounding alone. Each rounding moves a value by at most the unit roundoff
``U32 = 2**-24`` relative; a reordered sum of ``n`` terms moves by about ``sqrt(n) * U32``
relative (the rounding errors of its partial sums add like a random walk; the deterministic
worst case ``n * U32`` needs adversarial data, never random weights). Each layer on the path to
the output adds such a fresh error to the residual stream, which carries it on (pre-norm
blocks: the relative error is added to, not multiplied), so the output of ``layers`` layers
whose widest reduction has ``widest`` terms reproduces itself to the relative L2

    layers * sqrt(widest) * U32

which is :func:`reordered_rel_l2`. It is far below any real defect: a padded key attended to,
a wrong kept set or a swapped row changes the actions by whole percents, not by ulps.
"""

from __future__ import annotations

import math

#: float32 unit roundoff (half the spacing of floats at 1.0: ``torch.finfo(float32).eps / 2``)
U32 = 2.0**-24


def reordered_rel_l2(layers: int, widest: int) -> float:
    """The relative L2 by which a float32 forward through ``layers`` layers, whose widest sum has
    ``widest`` terms, can differ from itself with its sums taken in another order."""
    if layers < 1 or widest < 1:
        raise ValueError(f"layers and widest must be >= 1, got {layers}, {widest}")
    return layers * math.sqrt(widest) * U32


#: bfloat16 unit roundoff (8 significand bits: ``torch.finfo(bfloat16).eps / 2``)
U16 = 2.0**-9


def bf16_rounding_rel_l2(stores: int) -> float:
    """The relative L2 by which a bfloat16 forward can sit from the float32 forward of the same
    weights, or from another bfloat16 run of it (other kernels: a compiled graph, a native-bf16
    CPU), when ``stores`` activations on the path to the output are each rounded to bfloat16:
    each store moves its value by at most ``U16`` relative and the residual stream carries the
    errors on, adding them: ``stores * U16``. Which kernels a CPU has (native bf16 dot products
    accumulate in float32, emulated ones round their inputs) changes where inside that budget a
    run lands, not the budget."""
    if stores < 1:
        raise ValueError(f"stores must be >= 1, got {stores}")
    return stores * U16
