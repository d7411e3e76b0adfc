"""Sweep settings for ``jaxdqn sweep``: a grid (``lr=1e-4,2.5e-4 gamma=0.98,0.99``) or random
draws from ranges (``--random N`` with ``lr=1e-4:1e-2:log gamma=0.95:0.999``).

A setting is a dict from sweep names to values: ``jaxdqn.config.SWEEPABLE`` names, given as those
fields (``learning_rate``), as their config paths (``optim.learning_rate``) or as the alias ``lr``,
and ``learner.NAME`` for a value the run's learner declares of its own (``Learner.hyperparameters``;
``learner.huber_delta`` is ``huber_delta``). Anything else that a config holds changes array shapes
or the compiled program (network sizes, batch size, n-step, capacity, double, ...), so it is refused
with a message saying so: such settings need one process each.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from jaxdqn.config import SECTIONS, SWEEPABLE, TrainConfig

ALIASES = {"lr": "learning_rate", **{f"{section}.{field}": name for name, (section, field) in SWEEPABLE.items()}}
INTEGER = {"target_update_period"}


def shared_fields() -> set[str]:
    """Config fields (bare and dotted) that must stay the same across one process."""
    names = {f.name for f in dataclasses.fields(TrainConfig) if f.name not in SECTIONS}
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            if (section, f.name) not in SWEEPABLE.values():
                names |= {f.name, f"{section}.{f.name}"}
    return names


def resolve(name: str) -> str:
    """The sweep name ``name`` stands for, or a ``ValueError`` explaining why not."""
    name = name.replace("-", "_")
    if name in SWEEPABLE:
        return name
    if name in ALIASES:
        return ALIASES[name]
    if name.startswith("learner.") and len(name) > len("learner."):
        return name[len("learner.") :] if name[len("learner.") :] == "huber_delta" else name
    allowed = ", ".join(["lr", *SWEEPABLE, "learner.NAME"])
    if name in shared_fields():
        raise ValueError(
            f"{name} cannot vary within one sweep: it changes array shapes or the compiled program, so it is "
            f"shared by every member of a process (run one jaxdqn train or sweep per value). Sweepable: {allowed}."
        )
    raise ValueError(f"{name!r} is not a sweepable hyperparameter; choose from {allowed}.")


def parse_value(name: str, text: str):
    """``text`` as the type of ``name``: int for whole-number settings, else float."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{name}={text!r} is not a number.") from None
    if name in INTEGER:
        if not value.is_integer():
            raise ValueError(f"{name}={text!r} must be a whole number.")
        return int(value)
    return value


def split_spec(spec: str) -> tuple[str, str]:
    if "=" not in spec:
        raise ValueError(f"--grid entry {spec!r} must look like NAME=VALUES, e.g. lr=1e-4,2.5e-4 or gamma=0.95:0.999")
    name, values = spec.split("=", 1)
    return resolve(name), values


def grid(specs: list[str]) -> list[dict]:
    """Every combination of ``NAME=v1,v2,...`` specs, the first name varying slowest."""
    axes: dict[str, list] = {}
    for spec in specs:
        name, values = split_spec(spec)
        if name in axes:
            raise ValueError(f"--grid names {name} twice.")
        axes[name] = [parse_value(name, v) for v in values.split(",") if v]
        if not axes[name]:
            raise ValueError(f"--grid entry {spec!r} lists no values.")
    return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]


def random_settings(specs: list[str], count: int, seed: int) -> list[dict]:
    """``count`` settings drawn from ``NAME=LO:HI`` (uniform) or ``NAME=LO:HI:log`` (log-uniform)
    ranges with a numpy generator seeded by ``seed``; whole-number settings are rounded."""
    if count < 1:
        raise ValueError(f"--random {count} is invalid: draw at least 1 setting.")
    rng = np.random.default_rng(seed)
    ranges = []
    for spec in specs:
        name, text = split_spec(spec)
        parts = text.split(":")
        if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
            raise ValueError(f"--grid entry {spec!r} must be NAME=LO:HI or NAME=LO:HI:log with --random.")
        lo, hi = (float(parse_value(name, p)) for p in parts[:2])
        log = len(parts) == 3
        if not lo < hi or (log and lo <= 0):
            raise ValueError(f"--grid entry {spec!r} needs LO < HI (and LO > 0 for :log).")
        ranges.append((name, lo, hi, log))
    settings = []
    for _ in range(count):
        setting = {}
        for name, lo, hi, log in ranges:
            value = math.exp(rng.uniform(math.log(lo), math.log(hi))) if log else rng.uniform(lo, hi)
            setting[name] = round(value) if name in INTEGER else float(value)
        settings.append(setting)
    return settings


def setting_label(setting: dict) -> str:
    """``lr=0.0001 gamma=0.99``-style label of a setting."""
    short = {name: alias for alias, name in ALIASES.items() if "." not in alias}
    return " ".join(f"{short.get(name, name)}={value:g}" for name, value in setting.items()) or "base"
