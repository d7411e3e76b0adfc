"""The tabular programs: one seed's tabular step (``jaxdqn.tabular``) on packed inputs, vmapped
over seeds and jitted, as ``jaxdqn.core`` does for the deep agents.

A tabular step is a few scalar updates, so a call's cost is its dispatch: each seed's
transition, uniforms and policy value cross as one ``[S, 11]`` array, not eight.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn.tabular import methods as tabular


class TabularCore(NamedTuple):
    """Jitted, seed-batched entry points of a tabular run (``jaxdqn.tabular``): ``step(state [S],
    inputs [S, 11]) -> (state, actions [S])`` (the state donated; ``inputs`` packs each seed's
    ``Transition``, its uniforms ``u [4]`` and the policy's value, ``pack_tabular_inputs``) and
    ``acting_values(state) -> [S, N, A]``."""

    step: Callable
    acting_values: Callable


def pack_tabular_inputs(transition, u, value) -> np.ndarray:
    """``[S, 11]`` float32: a ``tabular.Transition`` of ``[S]`` arrays (states, actions and
    flags are exact in float32), ``u [S, 4]`` and ``value [S]``, so a step passes one array
    instead of eight (each costs dispatch time)."""
    columns = [np.asarray(field, np.float32)[:, None] for field in transition]
    return np.concatenate([*columns, np.asarray(u, np.float32), np.asarray(value, np.float32)[:, None]], axis=1)


def unpack_tabular_inputs(inputs):
    """``(Transition, u [4], value)`` of one seed's packed ``inputs [11]``."""
    s, a, r, terminated, s_next, learn = (inputs[i] for i in range(6))
    as_int = jnp.int32
    transition = tabular.Transition(
        s.astype(as_int), a.astype(as_int), r, terminated > 0, s_next.astype(as_int), learn > 0
    )
    return transition, inputs[6:10], inputs[10]


def make_tabular_core(step: Callable) -> TabularCore:
    """``step`` of one seed (``tabular.make_step``) on packed inputs and ``tabular.acting_values``,
    vmapped over seeds and jitted."""

    def packed_step(state, inputs):
        return step(state, *unpack_tabular_inputs(inputs))

    return TabularCore(
        step=jax.jit(jax.vmap(packed_step), donate_argnums=0), acting_values=jax.jit(jax.vmap(tabular.acting_values))
    )
