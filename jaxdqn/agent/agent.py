"""The agent as pure functions: ``make_agent(network, optimizer, learner="q_learning", ...) -> Agent``.

An agent is a network, an optimiser and a learner (``jaxdqn.agent.learners``: the loss). ``update`` is
the one gradient step every learner shares: the weighted loss, the optimiser, the target sync.
Variants are chosen by Python ``if`` when the functions are built (the learner: double or not,
Huber or L2); dueling lives in the network's head and n-step in the batch (``r_t``/``discount_t``
arrive folded by the replay), so one update serves every combination. Parameters are flax's own
tree (``{"params": {...}}``) held as a ``jaxdqn.agent.packing.Packed``: its small leaves (biases,
small kernels) in one vector, its large kernels whole, so the update reads each large kernel
where it lies and writes its gradient in the kernel's layout, while a network of many small
layers crosses each jitted call as one array or a few. The target copy and the optimiser's
moments are ``Packed`` of the same layout; ``QFunction`` takes either form.

Learners and acting read the network through a ``QFunction``: ``q(params, obs, key=None)`` is Q
(for a distributional head, the expectation of its distribution), ``q.logits`` the categorical
head's logits, and ``key`` draws fresh noise for noisy layers (``None``: their mean weights). The
noise of a network is a flat ``[D]`` vector of factors ``f(eps)`` of standard normals
(``networks.noise_factors``, ``QFunction.noise_size``), so the loop can draw it in blocks like the
actor's uniforms and pass it explicitly (``noise=``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxdqn.agent.learners import DrawnNoise, Learner, make_learner
from jaxdqn.agent.networks import noise_factors, noise_shapes, tree_size
from jaxdqn.agent.packing import pack, unpacked
from jaxdqn.state_paths import leaves
from jaxdqn.types import AgentState, Batch


class Agent(NamedTuple):
    """Pure functions of one seed's agent (batch over seeds with ``jax.vmap``).

    - ``init(key, example_obs [*obs_shape]) -> AgentState``, its hyperparameters at the values
      the agent, optimiser and learner were built with: the learning rate and clipping norm in
      the optimiser state (``opt_state.hyperparams``), ``tau`` and ``target_update_period`` in
      ``AgentState.hyper``, the learner's in ``AgentState.learner_hyper``. A sweep writes each
      member's own into those leaves (``jaxdqn.state_paths``).
    - ``update(state, batch, weights [B], log_metrics=True, member_axis=None) -> (state,
      priority [B], metrics)``:
      ``update`` with this agent's learner (``priority``: the learner's, ``|td|`` for Q-learning)
    - ``q_values(params, obs [N, *obs_shape], key=None) -> [N, A]``: the ``QFunction``
      (``q_values.logits``, ``q_values.noise_size``, ``noise=`` for explicit network noise)
    - ``network``: the flax module, ``network.apply(params, obs) -> [N, A]`` (``params``:
      ``AgentState.params.unpack()``, the tree ``{"params": ...}``)
    - ``learner``: the ``jaxdqn.agent.learners.Learner`` that ``update`` minimises
    """

    init: Callable
    update: Callable
    q_values: QFunction
    network: nn.Module
    learner: Learner


def unravel(shapes, flat):
    """The inverse of ``jax.flatten_util.ravel_pytree`` for a tree of ``shapes`` (one dtype):
    the leaves, in ``jax.tree`` order, are consecutive slices of the last axis of ``flat [...,
    P]`` (leading axes are kept: ``[..., *leaf.shape]``). Slices and reshapes only, so it takes a
    numpy ``flat`` as well as a jax one (ravel_pytree's own unravel runs JAX operations even on
    numpy input)."""
    leaves, treedef = jax.tree.flatten(shapes)
    sizes = [math.prod(leaf.shape) for leaf in leaves]
    ends = np.cumsum(sizes)
    starts = ends - sizes
    lead = flat.shape[:-1]
    parts = [
        flat[..., start:end].reshape(*lead, *leaf.shape) for leaf, start, end in zip(leaves, starts, ends, strict=True)
    ]
    return jax.tree.unflatten(treedef, parts)


@dataclasses.dataclass(frozen=True, eq=False)
class QFunction:
    """The network's read-outs on its parameters (the flax tree ``{"params": ...}``, or a
    ``Packed`` of it), as learners and acting call them.

    - ``q(params, obs [N, *obs_shape], key=None) -> Q [N, A]``; with ``key``, the noisy layers
      use one fresh draw of noise (``draw_noise``), else their mean weights
    - ``q.logits(params, obs, key=None) -> [N, A, atoms]``: a ``CategoricalHead``'s logits
    - ``q.apply(params, obs, noise [D] | [N, D] | None, method=None) -> Q [N, A]`` (or the
      output of ``method``): explicit noise (one draw for all rows, or one per row; ``None``: mean
      weights), the acting path's
    - ``q.support``: the categorical head's atoms ``[atoms]`` (numpy), else ``None``
    - ``q.noise_size(obs_shape, dtype) -> D`` (0: no noisy layers), ``q.noise_tree(noise, obs)``
      the ``"noise"`` collection of a flat ``[..., D]``
    """

    network: nn.Module

    @property
    def support(self) -> np.ndarray | None:
        return getattr(self.network.head, "support", None) if hasattr(self.network, "head") else None

    @functools.cache  # noqa: B019 (one QFunction per agent, a few observation shapes)
    def noise_shapes(self, feature_shape: tuple, dtype) -> dict:
        return noise_shapes(self.network, jax.ShapeDtypeStruct((1, *feature_shape), dtype))

    def noise_size(self, obs_shape: tuple, dtype) -> int:
        """``D``: the noise factors one draw of the network's noise takes for ``obs_shape``."""
        return tree_size(self.noise_shapes(tuple(obs_shape), jnp.dtype(dtype)))

    def noise_tree(self, noise, obs) -> dict:
        """The ``"noise"`` collection of ``noise [..., D]`` for observations like ``obs [N, ...]``."""
        return unravel(self.noise_shapes(tuple(obs.shape[1:]), jnp.dtype(obs.dtype)), noise)

    def draw_noise(self, key, obs):
        """``[D]`` noise factors for one pass over ``obs [N, ...]`` (``None``: no noisy layers);
        a ``DrawnNoise`` key's row, drawn ahead."""
        if isinstance(key, DrawnNoise):
            return key.rows
        size = self.noise_size(obs.shape[1:], obs.dtype)
        return noise_factors(key, (size,)) if size else None

    def apply(self, params, obs, noise=None, method=None):
        variables = unpacked(params)
        if noise is not None and self.noise_size(obs.shape[1:], obs.dtype):
            variables = {**variables, "noise": self.noise_tree(noise, obs)}
        return self.network.apply(variables, obs, method=method)

    def __call__(self, params, obs, key=None):
        noise = None if key is None else self.draw_noise(key, obs)
        return self.apply(params, obs, noise)

    def logits(self, params, obs, key=None):
        noise = None if key is None else self.draw_noise(key, obs)
        return self.apply(params, obs, noise, method="logits")


def make_optimizer(
    *,
    name: str = "adam",
    learning_rate: float = 2.5e-4,
    adam_eps: float = 1e-8,
    rmsprop_decay: float = 0.95,
    rmsprop_eps: float = 0.01 / 32**2,
    max_grad_norm: float | None = None,
) -> optax.GradientTransformation:
    """Adam (``name="adam"``), or centred RMSProp with epsilon inside the sqrt (Nature DQN,
    ``"rmsprop"``), after global-norm clipping to ``max_grad_norm`` unless it is ``None``.

    Built with ``optax.inject_hyperparams``: the learning rate and the clipping norm live in the
    optimiser state (``opt_state.hyperparams``), so members of one process may differ in them
    (a sweep writes them, ``jaxdqn.state_paths``).
    """

    if name not in ("adam", "rmsprop"):
        raise ValueError(f"name={name!r} is not an optimiser; choose 'adam' or 'rmsprop'.")
    clips = max_grad_norm is not None

    def build(learning_rate, max_grad_norm):
        if name == "adam":
            opt = optax.adam(learning_rate, eps=adam_eps)
        else:
            opt = optax.rmsprop(learning_rate, decay=rmsprop_decay, eps=rmsprop_eps, centered=True, eps_in_sqrt=True)
        return optax.chain(optax.clip_by_global_norm(max_grad_norm), opt) if clips else opt

    return optax.inject_hyperparams(build)(
        learning_rate=learning_rate, max_grad_norm=max_grad_norm if clips else math.inf
    )


# names a learner's metrics may not take: the update's own, the core's count of non-finite
# priorities, and the keys of every logged row
RESERVED_METRICS = frozenset({"loss", "grad_norm", "td_nonfinite", "step", "seed", "setting"})


def noise_ahead(key, step, passes: int, size: int):
    """``[P, D]``: the noise of update ``step``'s ``P`` network passes, the draws its key
    ``fold_in(key, step)`` would make through ``pass_keys`` and ``QFunction.draw_noise``."""
    keys = jax.random.split(jax.random.fold_in(key, step), passes)
    return jnp.stack([noise_factors(pass_key, (size,)) for pass_key in keys])


def init_state(
    key, example_obs, *, q_values: QFunction, optimizer, target: dict[str, float], learner: Learner
) -> AgentState:
    """One member's ``AgentState``: fresh parameters (the flax tree, ``Packed``; the target a copy),
    the optimiser's state (its injected learning rate and clipping norm at their built values),
    the target update's ``target`` values (``tau``, ``target_update_period``), the learner's
    ``hyperparameters``, each a ``[]`` float32 leaf that a sweep may set per member, and for a
    noisy network (with a learner that draws nothing itself) the first update's noise."""
    example_obs = jnp.asarray(example_obs)[None]
    net_key, key = jax.random.split(key)
    params = pack({"params": q_values.network.init(net_key, example_obs)["params"]})
    size = q_values.noise_size(example_obs.shape[1:], example_obs.dtype)
    noise = noise_ahead(key, 0, learner.noise_passes, size) if size and not learner.draws_noise else None
    return AgentState(
        params=params,
        target_params=params,
        opt_state=optimizer.init(params),
        step=jnp.zeros((), jnp.int32),
        key=key,
        hyper=leaves(target),
        learner_hyper=leaves(learner.hyperparameters),
        noise=noise,
    )


def update(
    state: AgentState,
    batch: Batch,
    weights,
    log_metrics=True,
    member_axis: str | None = None,
    *,
    learner: Learner,
    optimizer: optax.GradientTransformation,
    q_values: QFunction | None = None,
    target_network: bool = True,
):
    """One gradient step of ``learner``'s loss: ``(state, batch, weights [B], log_metrics=True,
    member_axis=None) -> (state, priority [B], metrics)``.

    Minimises ``mean_b weights[b] * per_sample[b]``, then every ``target_update_period`` updates
    sets ``target <- tau * online + (1 - tau) * target`` (``optax.incremental_update``; ``tau = 1``
    is the hard copy). ``tau`` and the period are the member's (``state.hyper``), and the learner
    reads its own values (``state.learner_hyper``). Without a ``target_network`` the target is the
    online network after every update, so each loss bootstraps from the online parameters it starts
    from (no gradient flows through ``target_params``): the ablation of the target network, with
    every learner unchanged. Metrics: ``loss`` (the weighted mean), the learner's, and
    ``grad_norm``, which is a pass over every parameter: it is computed only where ``log_metrics``
    (a bool, or a traced one: a ``lax.cond``, so one of an unbatched flag under vmap skips the pass)
    holds, else 0. The step cycle asks for it on the updates whose metrics the loop logs.

    ``member_axis``: the name of the ``vmap`` axis over members, where there is one. The target
    sync then runs under a ``lax.cond`` on "due for any member" (members update in lockstep, so
    they are due together unless a sweep gives them different periods), which skips a pass over
    every parameter on the updates between syncs; without the axis name, vmap turns the cond into
    a select that makes the pass on every update. The loss gets a key fresh for each update
    (``fold_in(state.key, step)``) where the learner draws noise or ``q_values`` has noisy layers,
    else ``None``; for a noisy network whose learner draws nothing itself, the draws that key
    would give, made one update ahead (``state.noise``, ``learners.DrawnNoise``).
    """
    tau, target_update_period = state.hyper["tau"], state.hyper["target_update_period"].astype(jnp.int32)
    obs = batch.obs_tm1
    if state.noise is not None:  # a noisy network's, drawn one update ahead
        loss_key: Any = DrawnNoise(state.noise)
    else:
        draws = learner.draws_noise or (q_values is not None and q_values.noise_size(obs.shape[1:], obs.dtype) > 0)
        loss_key = jax.random.fold_in(state.key, state.step) if draws else None

    def objective(params):
        per_sample, priority, metrics = learner.loss(params, state.target_params, batch, loss_key, state.learner_hyper)
        return jnp.mean(weights * per_sample), (priority, metrics)

    (loss, (priority, learner_metrics)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    step = state.step + 1
    if target_network:
        due = step % target_update_period == 0
        due_anywhere = due if member_axis is None else jax.lax.psum(due.astype(jnp.int32), member_axis) > 0

        def sync(target):
            synced = optax.incremental_update(params, target, tau)
            return jax.tree.map(lambda new, old: jnp.where(due, new, old), synced, target)

        target_params = jax.lax.cond(due_anywhere, sync, lambda target: target, state.target_params)
    else:
        target_params = params
    clashes = RESERVED_METRICS & set(learner_metrics)
    if clashes:  # raised while tracing, before any compute
        raise ValueError(f"the learner's metrics {sorted(clashes)} use names reserved for {sorted(RESERVED_METRICS)}.")
    grad_norm = jax.lax.cond(log_metrics, optax.tree.norm, lambda _: jnp.zeros((), jnp.float32), grads)
    metrics = {"loss": loss, **learner_metrics, "grad_norm": grad_norm}
    noise = None if state.noise is None else noise_ahead(state.key, step, *state.noise.shape)
    new_state = state._replace(params=params, target_params=target_params, opt_state=opt_state, step=step, noise=noise)
    return new_state, priority, metrics


def make_agent(
    network: nn.Module,
    optimizer: optax.GradientTransformation,
    learner: str | Learner = "q_learning",
    *,
    tau: float = 1.0,
    target_update_period: int = 50,
    target_network: bool = True,
    **learner_settings,
) -> Agent:
    """Bind a Q-network ``[B, *obs] -> [B, A]``, an optimiser and a learner into an ``Agent``.

    ``learner``: a registered learner's name, built on the network's ``QFunction`` with
    ``learner_settings`` (``jaxdqn.agent.learners.make_learner``; ``"q_learning"`` takes
    ``double``, ``loss`` and ``huber_delta``), or a ``Learner`` built on ``QFunction(network)``,
    which changes the learning rule and keeps everything else. The target network follows the
    online one every ``target_update_period`` updates by ``tau`` (Polyak; 1 copies), or is the
    online network itself with ``target_network=False``.
    """
    q_values = QFunction(network)
    if isinstance(learner, str):
        learner = make_learner(learner, q_values, **learner_settings)
    elif learner_settings:
        raise TypeError(f"learner settings {sorted(learner_settings)} are for a learner by name; this one is built.")
    return Agent(
        init=functools.partial(
            init_state,
            q_values=q_values,
            optimizer=optimizer,
            target={"tau": tau, "target_update_period": target_update_period},
            learner=learner,
        ),
        update=functools.partial(
            update,
            learner=learner,
            optimizer=optimizer,
            q_values=q_values,
            target_network=target_network,
        ),
        q_values=q_values,
        network=network,
        learner=learner,
    )
