"""The errors that stop a run and say why, in one line: ``NonFiniteError`` for NaN or Inf in its
computation, ``RunFault`` for a fault outside it (a full disk, a damaged checkpoint), told apart
from other errors here.

Kept free of heavy imports so that the command line can catch them without loading orbax or
gymnasium.
"""

from __future__ import annotations

import errno


class NonFiniteError(FloatingPointError):
    """NaN or Inf reached the run; the message names the env step and the seed."""


class RunFault(RuntimeError):
    """A run stopped by a fault outside its computation (a full disk, a damaged checkpoint); the
    message says what failed, where, and how to go on."""


def disk_is_full(error: BaseException) -> bool:
    """Whether ``error`` or an error it was raised from says the disk is full: ``ENOSPC`` (or a
    quota's ``EDQUOT``) as an ``OSError``, or in the message of TensorStore's writers, which
    orbax raises as ``ValueError``."""
    seen: BaseException | None = error
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(seen) or "os_error_code='28'" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def cause_line(error: BaseException, limit: int = 300) -> str:
    """``error`` as one line of at most ``limit`` characters: its type and the first line of its
    message (orbax's can be long and span lines)."""
    text = (str(error).strip().splitlines() or [""])[0]
    text = f"{type(error).__name__}: {text}"
    return text if len(text) <= limit else text[: limit - 3] + "..."
