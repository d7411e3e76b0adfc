"""Packed trees: small leaves in one vector per dtype, large leaves whole, the tree given back."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxdqn.agent.packing import PACK_BELOW, Packed, layout_of, pack, packed_like, unpacked


def example_tree():
    return {
        "a": {"kernel": jnp.arange(12.0).reshape(3, 4), "bias": jnp.ones(4)},
        "big": jnp.arange(float(PACK_BELOW)).reshape(2, PACK_BELOW // 2),
        "count": jnp.array([3, 4], jnp.int32),
        "z": jnp.full((2, 2), 7.0),
    }


def test_small_leaves_pack_into_one_vector_per_dtype_and_large_ones_stay_whole():
    tree = example_tree()
    packed = pack(tree)
    assert [v.dtype for v in packed.vectors] == [jnp.float32, jnp.int32]  # first seen first
    assert [v.shape for v in packed.vectors] == [(4 + 12 + 4,), (2,)]  # bias, kernel, z in tree order
    assert packed.large[0] is tree["big"]
    assert len(jax.tree.leaves(packed)) == 3
    jax.tree.map(np.testing.assert_array_equal, packed.unpack(), tree)
    assert jax.tree.structure(packed.unpack()) == jax.tree.structure(tree)


def test_a_packed_tree_keeps_its_layout_through_optax_vmap_and_jit():
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.zeros(3)}
    packed = pack(tree)
    opt_state = optax.adam(1e-3).init(packed)
    assert isinstance(opt_state[0].mu, Packed) and opt_state[0].mu.layout == packed.layout
    members = jax.vmap(lambda scale: jax.tree.map(lambda x: x * scale, packed))(jnp.arange(3.0))
    assert members.vectors[0].shape == (3, 9)
    unpacked_members = members.unpack()  # leading member axis kept
    np.testing.assert_array_equal(unpacked_members["w"][2], 2 * tree["w"])
    doubled = jax.jit(lambda p: jax.tree.map(lambda x: 2 * x, p))(packed)
    np.testing.assert_array_equal(doubled.unpack()["b"], 2 * tree["b"])


def test_the_gradient_through_unpack_is_the_trees_gradient_packed():
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.linspace(-1.0, 1.0, 3)}

    def loss(params):
        return jnp.sum(jnp.tanh(jnp.ones(2) @ params["w"] + params["b"]) ** 2)

    packed = pack(tree)
    grad_packed = jax.grad(lambda p: loss(p.unpack()))(packed)
    jax.tree.map(np.testing.assert_allclose, grad_packed.unpack(), jax.grad(loss)(tree))


def test_numpy_members_unpack_into_views_and_repack_with_the_layout():
    layout = layout_of({"w": jnp.zeros((2, 3)), "b": jnp.zeros(3)})
    members = {"w": np.arange(24.0, dtype=np.float32).reshape(4, 2, 3), "b": np.ones((4, 3), np.float32)}
    packed = pack(members, layout)
    assert isinstance(packed.vectors[0], np.ndarray) and packed.vectors[0].shape == (4, 9)
    back = packed.unpack()
    assert np.shares_memory(back["w"], packed.vectors[0])
    jax.tree.map(np.testing.assert_array_equal, back, members)


def test_unpacked_and_packed_like_are_inverse_on_a_state_with_packed_parts():
    params = pack(example_tree())
    state = {"params": params, "opt": optax.sgd(0.1, momentum=0.9).init(params), "step": jnp.zeros((), jnp.int32)}
    plain = unpacked(state)
    assert not any(isinstance(node, Packed) for node in jax.tree.leaves(plain, is_leaf=lambda n: isinstance(n, Packed)))
    assert set(plain["params"]) == {"a", "big", "count", "z"}
    again = packed_like(state, plain)
    assert jax.tree.structure(again) == jax.tree.structure(state)
    jax.tree.map(np.testing.assert_array_equal, again, state)


def test_a_tree_of_other_leaves_is_refused_by_the_layout():
    layout = layout_of({"w": jnp.zeros((2, 3))})
    with pytest.raises(ValueError, match=r"does not have the leaves of the layout's tree \(\[\(2, 3\)\]\)"):
        pack({"w": jnp.zeros((3, 2))}, layout)
    with pytest.raises(ValueError, match="does not have the leaves"):
        pack({"v": jnp.zeros((2, 3))}, layout)
