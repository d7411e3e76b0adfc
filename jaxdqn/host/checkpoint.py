"""Orbax checkpoints of a whole run: ``RUN/checkpoints/STEP/`` with five items.

- ``agent``: the agents of all seeds (params, target, optimiser, update count, key), alone so
  that evaluation reads only them.
- ``train_state``: the rest of the ``TrainState`` (replay storage, cursor, sum tree and max
  priority; actor and noise block; pending TD errors). RNG keys are saved as
  ``jax.random.key_data`` and both items are restored onto the devices and key types of a
  template state.
- ``loop``: the host loop's arrays (``jaxdqn.host.loop.LoopState``) and the latest update's metrics.
- ``meta`` (JSON): step, vector-step iteration, evaluations done, bytes of ``metrics.jsonl``
  written, wall time so far, and the envs' pickled state (base64) or ``null``.
- ``config`` (JSON): the resolved ``TrainConfig``.

In a multi-host run (``jaxdqn.host.distributed``) all processes save one checkpoint together: the
member-axis leaves become global arrays whose member axis spans the processes, and ``meta``
holds one entry per process; each process restores its own members and entry.

Saves go through orbax's ``CheckpointManager``: written into ``STEP.orbax-checkpoint-tmp`` and
renamed when complete, so a process killed during a save leaves the previous checkpoint as the
latest one; only the newest ``keep`` are kept. Saves are asynchronous: the state is copied to
host memory first, so the training loop may donate its device buffers at once.
"""

from __future__ import annotations

import base64
import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxdqn.host import distributed
from jaxdqn.host.loop import ADDED_FIELDS, RENAMED_FIELDS, LoopState
from jaxdqn.types import Hyper, TrainState

CHECKPOINTS = "checkpoints"


class Restored(NamedTuple):
    state: TrainState
    loop: LoopState
    meta: dict  # with "envs": the pickled env state as bytes, or None


def is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_host(tree):
    """Numpy copy of ``tree``; typed keys become their ``key_data`` (uint32)."""
    return jax.tree.map(lambda x: np.asarray(jax.random.key_data(x) if is_key(x) else x), tree)


def savable(tree):
    """``to_host(tree)``; in a multi-host run its member-axis leaves become global arrays over
    all processes (``distributed.global_members``), which orbax writes block by block."""
    host = to_host(tree)
    return jax.tree.map(distributed.global_members, host) if distributed.is_multi_process() else host


def local_part(tree):
    """This process's members of a restored ``savable`` tree, as numpy."""
    return jax.tree.map(distributed.local_members, tree)


def like_template(saved, template):
    """``saved`` (numpy, from ``to_host``) on the devices of ``template``, keys re-typed."""

    def one(value, like):
        value = jax.device_put(value, like.sharding)
        return jax.random.wrap_key_data(value, impl=jax.random.key_impl(like)) if is_key(like) else value

    return jax.tree.map(one, saved, template)


def without_agent(state: TrainState) -> TrainState:
    """``state`` with its agent left out (saved as an item of its own)."""
    return state._replace(agent=None)  # type: ignore[arg-type]


def own_meta(saved) -> dict:
    """This process's entry of a saved ``meta`` (a multi-host run saves one per process; read in
    one process, e.g. by ``jaxdqn eval``, its first)."""
    saved = dict(saved)
    if "processes" not in saved:
        return saved
    return dict(saved["processes"][jax.process_index() if distributed.is_multi_process() else 0])


def checkpoint_dir(run_dir) -> Path:
    return Path(run_dir).absolute() / CHECKPOINTS


class RunCheckpoints:
    """The checkpoints of one run folder: ``save`` / ``restore`` / ``restore_config``."""

    def __init__(self, run_dir, keep: int = 2, *, create: bool = True):
        directory = checkpoint_dir(run_dir)
        if not create and not directory.is_dir():
            raise ValueError(f"run_dir={str(run_dir)!r} has no {CHECKPOINTS}/ folder; is it a jaxdqn run with out=?")
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
        handlers: dict = {name: ocp.StandardCheckpointHandler() for name in ("agent", "train_state", "loop")}
        handlers |= {name: ocp.JsonCheckpointHandler() for name in ("meta", "config")}
        # the handlers are named up front so that a fresh manager can read items' metadata
        self.manager = ocp.CheckpointManager(directory, options=options, item_handlers=handlers)
        self.directory = directory

    def steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def pick(self, step: int | None) -> int:
        """``step``, or the latest, checked against the saved steps."""
        steps = self.steps()
        if not steps:
            raise ValueError(f"no complete checkpoint in {self.manager.directory}")
        if step is None:
            return max(steps)
        if step not in steps:
            raise ValueError(f"checkpoint={step} is not saved; saved steps: {sorted(steps)}")
        return step

    def save(self, step: int, state: TrainState, loop: LoopState, meta: dict, config: dict) -> None:
        """Save ``step`` (in a multi-host run every process calls it, with its own members,
        loop and meta)."""
        envs = meta.get("envs")
        meta = {**meta, "envs": None if envs is None else base64.b64encode(envs).decode("ascii")}
        if distributed.is_multi_process():
            meta = {"step": step, "processes": distributed.gather_json(meta)}
        self.manager.save(
            step,
            args=ocp.args.Composite(
                agent=ocp.args.StandardSave(savable(state.agent)),
                train_state=ocp.args.StandardSave(savable(without_agent(state))),
                loop=ocp.args.StandardSave(savable(loop.to_tree())),
                meta=ocp.args.JsonSave(meta),
                config=ocp.args.JsonSave(config),
            ),
        )

    def restore(self, template: TrainState, step: int | None = None) -> Restored:
        """The run at ``step`` (default: latest); ``template`` (e.g. a fresh ``Core.init``) gives
        the tree structure, devices and key types."""
        step = self.pick(step)
        self.check_layout(step)
        restored = self.manager.restore(
            step,
            args=ocp.args.Composite(
                agent=ocp.args.StandardRestore(savable(template.agent)),
                train_state=ocp.args.StandardRestore(savable(without_agent(template))),
                loop=ocp.args.StandardRestore(self.target(step, "loop", sharded=True)),
                meta=ocp.args.JsonRestore(),
            ),
        )
        meta = own_meta(restored.meta)
        meta["envs"] = None if meta["envs"] is None else base64.b64decode(meta["envs"])
        rest, agent, loop = local_part(restored.train_state), local_part(restored.agent), local_part(restored.loop)
        state = like_template(rest._replace(agent=agent), template)
        return Restored(state, LoopState.from_tree(loop), meta)

    def check_layout(self, step: int) -> None:
        """Raise ``ValueError`` if checkpoint ``step`` holds a training or loop state of other
        fields, or another number of ``Hyper`` values per member, than this version of jaxdqn
        has (a checkpoint of another version)."""
        saved = self.manager.item_metadata(step)
        expected = {
            "train_state": set(TrainState._fields),  # the agent's field is saved empty
            "loop": {field.name for field in dataclasses.fields(LoopState)},
        }
        for item, names in expected.items():
            found = set(saved[item].tree)
            if item == "loop":
                found = {RENAMED_FIELDS.get(name, name) for name in found} | ADDED_FIELDS
            if found != names:
                raise ValueError(
                    f"checkpoint {step} in {self.directory} holds a {item} with fields {sorted(found)}, but this "
                    f"version of jaxdqn has {sorted(names)}: written by another version; resume it with that one."
                )
        saved_hyper = saved["train_state"].tree["hyper"].shape[-1]
        if saved_hyper != len(Hyper._fields):
            raise ValueError(
                f"checkpoint {step} in {self.directory} holds {saved_hyper} hyperparameters per member, but this "
                f"version of jaxdqn has {len(Hyper._fields)} ({', '.join(Hyper._fields)}): written by another "
                "version; resume it with that one."
            )

    def target(self, step: int, item: str, sharded: bool):
        """A restore target for ``item`` from its saved metadata: numpy arrays, or with
        ``sharded`` in a multi-host run, global arrays of the members (``savable``'s layout)."""
        sharding = distributed.member_sharding() if sharded and distributed.is_multi_process() else None

        def one(saved):
            if sharding is not None and len(saved.shape):
                return jax.ShapeDtypeStruct(saved.shape, saved.dtype, sharding=sharding)
            return np.zeros(saved.shape, saved.dtype)

        return jax.tree.map(one, self.manager.item_metadata(step)[item].tree)

    def restore_params(self, step: int | None = None) -> np.ndarray:
        """The online parameters ``[S, P]`` of all seeds (of all processes of a multi-host
        run), as numpy (for evaluation, in one process)."""
        step = self.pick(step)
        target = self.target(step, "agent", sharded=False)
        restored = self.manager.restore(
            step, args=ocp.args.Composite(agent=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore())
        )
        params = np.asarray(restored.agent["params"])  # process by process in a multi-host run
        processes = restored.meta.get("processes")
        if processes is None:
            return params
        groups = len(processes[0].get("settings") or [{}])
        return distributed.setting_major(params.reshape(len(processes), -1, *params.shape[1:]), groups)

    def restore_meta(self, step: int | None = None) -> dict:
        """The ``meta`` item of this process (env state left base64-encoded)."""
        restored = self.manager.restore(self.pick(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return own_meta(restored.meta)

    def restore_config(self, step: int | None = None) -> dict:
        restored = self.manager.restore(self.pick(step), args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(restored.config)

    def close(self) -> None:
        """Wait for the pending save, then release the manager."""
        self.manager.wait_until_finished()
        self.manager.close()
