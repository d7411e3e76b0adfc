"""Named entries of a seam that a config or an argument picks by name: learners, actors, samplers.

A ``Registry`` is a dict from name to entry (a builder, or a bundle of functions) that knows the
config field that names it, so an unknown name is refused with the field, the value and the names
there are, before any compute. A fork adds its own with ``register`` (as a decorator or a call)
and then names it like a built-in one.
"""

from __future__ import annotations

from typing import Any


class Registry(dict):
    """``{name: entry}`` of one seam; ``field`` is what picks it (``"learner"``), ``how`` how a
    user adds one (``"jaxdqn.agent.learners.register_learner"``)."""

    def __init__(self, field: str, how: str, entries: dict[str, Any]):
        super().__init__(entries)
        self.field, self.how = field, how

    def register(self, name: str, entry: Any = None) -> Any:
        """``register(name, entry)``, or ``@register(name)`` over the entry; returns the entry."""

        def add(value: Any) -> Any:
            self[name] = value
            return value

        return add if entry is None else add(entry)

    def lookup(self, name: str) -> Any:
        """The entry called ``name``; an unknown one raises ``ValueError`` naming the choices."""
        if name not in self:
            raise ValueError(
                f"{self.field}={name!r} is unknown: choose one of {sorted(self)}, or register it with {self.how}."
            )
        return self[name]
