"""Orbax checkpoints of a whole run: ``RUN/checkpoints/STEP/`` with five items.

- ``agent``: the agents of all seeds (params, target, optimiser, update count, key), alone so
  that evaluation reads only them; saved unpacked (``jaxdqn.agent.packing.unpacked``: flax's parameter
  tree, leaf by leaf) and packed again on restore with the template's layout.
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
renamed when complete, so a process killed during a save, or a save that fails (a full disk),
leaves the previous checkpoint as the latest one; only the newest ``keep`` are kept. Saves are
asynchronous: the state is copied to host memory first, so the training loop may donate its
device buffers at once, and a save's failure surfaces when the next save or ``close`` waits for
it. Both faults a long run meets stop it with a ``RunFault`` whose one line says what happened:

- a save that fails names the checkpoint being written, why (the disk is full, or the error),
  the newest complete checkpoint and the ``--resume`` command;
- a checkpoint that cannot be read (a damaged or half-deleted file) is reported by step and path;
  reading the latest (resume, evaluation) then goes on from the newest one that can be read,
  with a warning, and refuses only when none can.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple, TypeVar

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxdqn.agent.packing import packed_like, unpacked
from jaxdqn.host import distributed
from jaxdqn.host.faults import RunFault, cause_line, disk_is_full
from jaxdqn.host.loop import ADDED_FIELDS, RENAMED_FIELDS, LoopState
from jaxdqn.members import TrainState

CHECKPOINTS = "checkpoints"
T = TypeVar("T")


class OtherVersion(ValueError):
    """A checkpoint written by another version of jaxdqn (other state fields): not damage, so
    reading does not fall back to an older checkpoint, which has the same layout."""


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
        self.run_dir = Path(run_dir)
        self.pending: int | None = None  # the step of the save in flight

    def steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def complete_steps(self) -> list[int]:
        """The steps whose checkpoint folder was completed (renamed from its temporary name), as
        found on disk now, sorted."""
        if not self.directory.is_dir():
            return []
        return sorted(int(path.name) for path in self.directory.iterdir() if path.name.isdigit() and path.is_dir())

    def fault(self, what: str, error: BaseException) -> RunFault:
        """The ``RunFault`` of a failed write: ``what`` failed (e.g. "checkpoint 3000 could not be
        written to PATH"), why, the newest complete checkpoint and how to continue."""
        full = disk_is_full(error)
        steps = self.complete_steps()
        if self.pending is not None and self.pending not in steps:
            what += f", while checkpoint {self.pending} was being written (it is not complete)"
        if steps:
            then = "free space on that disk, then continue" if full else "continue"
            after = f"the newest complete checkpoint is {steps[-1]}; {then} with: jaxdqn train --resume {self.run_dir}"
        else:
            after = "no checkpoint is complete, so the run cannot be resumed: start it again"
        return RunFault(f"{'the disk is full: ' if full else ''}{what} ({cause_line(error)}); {after}")

    def write_failure(self, step: int, error: BaseException) -> RunFault:
        return self.fault(f"checkpoint {step} could not be written to {self.directory / str(step)}", error)

    def finish(self) -> None:
        """Wait for the save in flight; its failure raises ``RunFault`` naming its step."""
        step, self.pending = self.pending, None
        try:
            self.manager.wait_until_finished()
        except Exception as error:
            if step is None:
                raise
            raise self.write_failure(step, error) from error

    def read(self, step: int | None, reader: Callable[[int], T]) -> T:
        """``reader(step)``; with ``step=None``, ``reader`` of the newest checkpoint it can read.
        A checkpoint that cannot be read (a damaged file) is reported by step and path: with
        ``step=None`` in a warning, and the next older one is tried; ``RunFault`` when none can
        be read, or ``step`` cannot."""
        candidates = [self.pick(step)] if step is not None else sorted(self.steps(), reverse=True)
        if not candidates:
            self.pick(None)  # raises, naming the folder
        failures = []
        for candidate in candidates:
            try:
                value = reader(candidate)
            except OtherVersion:
                raise
            except Exception as error:
                where = self.directory / str(candidate)
                failures.append(f"checkpoint {candidate} at {where} cannot be read ({cause_line(error)})")
                continue
            if failures:
                going_on = f"continuing from checkpoint {candidate}, the newest that can be read"
                # one place of issue: resuming reads the config, then the state, and warns once
                warnings.warn(f"{'; '.join(failures)}: {going_on}", stacklevel=1)
            return value
        if step is not None:
            others = sorted(set(self.steps()) - {step})
            raise RunFault(f"{failures[0]}; the other saved checkpoints: {others}")
        raise RunFault(f"no checkpoint of {self.run_dir} can be read: {'; '.join(failures)}")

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
        self.finish()  # the previous save's failure is named by its own step
        try:
            self.manager.save(
                step,
                args=ocp.args.Composite(
                    agent=ocp.args.StandardSave(savable(unpacked(state.agent))),
                    train_state=ocp.args.StandardSave(savable(without_agent(state))),
                    loop=ocp.args.StandardSave(savable(loop.to_tree())),
                    meta=ocp.args.JsonSave(meta),
                    config=ocp.args.JsonSave(config),
                ),
            )
        except Exception as error:
            raise self.write_failure(step, error) from error
        self.pending = step

    def restore(self, template: TrainState, step: int | None = None) -> Restored:
        """The run at ``step`` (default: the newest that can be read, see ``read``); ``template``
        (e.g. a fresh ``Core.init``) gives the tree structure, devices and key types."""
        return self.read(step, lambda candidate: self.restore_step(template, candidate))

    def restore_step(self, template: TrainState, step: int) -> Restored:
        self.check_layout(step)
        restored = self.manager.restore(
            step,
            args=ocp.args.Composite(
                agent=ocp.args.StandardRestore(savable(unpacked(template.agent))),
                train_state=ocp.args.StandardRestore(savable(without_agent(template))),
                loop=ocp.args.StandardRestore(self.target(step, "loop", sharded=True)),
                meta=ocp.args.JsonRestore(),
            ),
        )
        meta = own_meta(restored.meta)
        meta["envs"] = None if meta["envs"] is None else base64.b64decode(meta["envs"])
        rest, agent, loop = local_part(restored.train_state), local_part(restored.agent), local_part(restored.loop)
        state = like_template(rest._replace(agent=packed_like(template.agent, agent)), template)
        return Restored(state, LoopState.from_tree(loop), meta)

    def check_layout(self, step: int, params_only: bool = False) -> None:
        """Raise ``OtherVersion`` if checkpoint ``step`` holds a training or loop state of other
        fields than this version of jaxdqn has (a checkpoint of another version), naming the
        version that wrote it where its layout tells; with ``params_only``, only if its
        parameters are laid out otherwise (what evaluation reads)."""
        saved = self.manager.item_metadata(step)
        where = f"checkpoint {step} in {self.directory}"
        if not isinstance(saved["agent"].tree["params"], dict):
            raise OtherVersion(
                f"{where} holds its parameters as one flat vector per member: written by jaxdqn 0.1.0; this version "
                "(0.2.0 on) keeps flax's parameter tree. Resume or evaluate it with jaxdqn 0.1.0."
            )
        if params_only:
            return
        if "hyper" in saved["train_state"].tree:
            raise OtherVersion(
                f"{where} holds every member's hyperparameters packed in one vector: written by jaxdqn 0.2.0; this "
                "version (0.3.0 on) keeps them with the pieces that read them (the optimiser, agent, learner, replay "
                "and actor states). Resume it with jaxdqn 0.2.0; jaxdqn eval reads its parameters as they are."
            )
        expected = {
            "train_state": set(TrainState._fields),  # the agent's field is saved empty
            "loop": {field.name for field in dataclasses.fields(LoopState)},
        }
        for item, names in expected.items():
            found = set(saved[item].tree)
            if item == "loop":
                found = {RENAMED_FIELDS.get(name, name) for name in found} | ADDED_FIELDS
            if found != names:
                raise OtherVersion(
                    f"{where} holds a {item} with fields {sorted(found)}, but this version of jaxdqn has "
                    f"{sorted(names)}: written by another version; resume it with that one."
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

    def restore_params(self, step: int):
        """The online parameters of all seeds (of all processes of a multi-host run) at
        ``step``: the tree ``{"params": ...}`` of numpy leaves ``[S, *shape]`` (for evaluation,
        in one process)."""
        self.check_layout(step, params_only=True)
        target = self.target(step, "agent", sharded=False)
        restored = self.manager.restore(
            step, args=ocp.args.Composite(agent=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore())
        )
        params = jax.tree.map(np.asarray, restored.agent["params"])  # process by process in a multi-host run
        processes = restored.meta.get("processes")
        if processes is None:
            return params
        groups = len(processes[0].get("settings") or [{}])
        return jax.tree.map(
            lambda leaf: distributed.setting_major(leaf.reshape(len(processes), -1, *leaf.shape[1:]), groups), params
        )

    def restore_meta(self, step: int) -> dict:
        """The ``meta`` item of this process at ``step`` (env state left base64-encoded)."""
        restored = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return own_meta(restored.meta)

    def restore_config(self, step: int) -> dict:
        """The resolved ``TrainConfig`` saved at ``step``, as a dict."""
        restored = self.manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(restored.config)

    def close(self) -> None:
        """Wait for the save in flight (its failure raises ``RunFault``), then release the manager."""
        try:
            self.finish()
        except BaseException:
            with contextlib.suppress(Exception):  # the failed save fails the manager's close too
                self.manager.close()
            raise
        self.manager.close()
