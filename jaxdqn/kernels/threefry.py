"""JAX's threefry hash lowered without a loop on CPU, as JAX lowers it elsewhere: the same bits.

Every ``jax.random`` draw of the default key type is the ``threefry2x32`` hash. On CPU, JAX lowers
it as a ``fori_loop`` over its five groups of rounds, which keeps compilation short; XLA:CPU runs
the loop's body as its own kernels once per trip, and for the small draws of an update (a batch
of replay indices, a noisy layer's factors) launching them costs more than the hash does.
``unroll_on_cpu()`` registers for CPU the unrolled lowering JAX uses on other platforms, deciding
when each program is lowered: with the CPU kernels switched off (``JAXDQN_CPU_KERNELS=0``,
``jaxdqn.kernels.dispatch``) it lowers JAX's rolled loop. Either way the values are the hash's
(a test holds them bit for bit to the rolled loop's); only the program differs.

It uses JAX internals (``jax._src.random.threefry2x32``, ``jax._src.interpreters.mlir``). Where
they are not what it expects, it registers nothing and warns once, and JAX's own lowering stays.
``jaxdqn.core`` calls it on import, so it applies to every CPU program of the process.
"""

from __future__ import annotations

import functools
import warnings

from jaxdqn.kernels import dispatch


def lowering_rules():
    """``(primitive, rolled, unrolled)``: JAX's threefry primitive and its two lowering rules,
    or ``None`` where this JAX does not have them."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32
    except ImportError:
        return None
    primitive = getattr(threefry2x32, "threefry2x32_p", None)
    rolled = getattr(threefry2x32, "_threefry2x32_cpu_lowering_rule", None)
    unrolled = getattr(threefry2x32, "_threefry2x32_lowering_rule", None)
    if primitive is None or rolled is None or unrolled is None or not hasattr(mlir, "register_lowering"):
        return None
    return primitive, rolled, unrolled


@functools.cache
def unroll_on_cpu() -> bool:
    """Register the CPU lowering of threefry that unrolls its rounds where the CPU kernels are
    switched on (see the module docstring); whether it could. Once per process."""
    rules = lowering_rules()
    if rules is None:
        warnings.warn(
            "jaxdqn.kernels.threefry: this JAX does not lower threefry as jaxdqn expects, so its rolled CPU loop "
            "stays (the same random numbers, slower).",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    primitive, rolled, unrolled = rules
    from jax._src.interpreters import mlir

    def lower(ctx, *args, **kwargs):
        rule = unrolled if dispatch.switched_on() else rolled
        return rule(ctx, *args, **kwargs)

    mlir.register_lowering(primitive, lower, platform="cpu")
    return True
