"""The optional CPU kernels under the pure core: numba-compiled XLA FFI handlers for the sum tree
(``sum_tree``) and the replay (``replay``), the FFI plumbing (``numba_ffi``), the switch and the
fallback (``dispatch``), the array layouts they share with the jnp code (``layout``), and
``threefry``: JAX's random hash lowered on CPU without its loop (the same bits, one switch).

Each kernel's jnp program in the core is its specification: ``dispatch.kernel_or_definition``
runs the jnp program on other platforms, with ``JAXDQN_CPU_KERNELS=0``, or where a kernel cannot
load. This layer imports nothing of the core, so the core can import it and not the reverse.
"""
