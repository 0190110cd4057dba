"""What keeps a run honest when things go wrong around it: one writer per directory, stops on
SIGTERM / SIGINT at safe points, and divergence treated as an error, never as a result.

- `exclusive(directory)`: an OS file lock (`flock`) on `directory/.lock` for the holder's
  lifetime; the OS drops it when the process dies, so a kill -9 never leaves a stale lock. A
  second process is refused at once (`DirectoryLocked`, naming the holder's PID), or, with
  `wait` (a dataset's collection: several seeds started together need the same one), told in
  one line and blocked until the holder is done.
- `install_stop_handlers()` (the entry point calls it): the first SIGTERM or SIGINT only asks
  for a stop, which the loops honour at their next safe point (`check_stop()`: after an epoch's
  checkpoint, between C's rollouts, between shards), raising `StopRequested`; a second one stops
  at once. Everything on disk is crash-safe either way (a resumed run repeats exactly).
- `Diverged`: a model's loss or parameters became non-finite (or, for M, absurdly large); the
  message names the model, member, task and epoch. The loops raise it before checkpointing the
  diverged state, so the last good checkpoint stays the newest.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

LOCK_FILE = ".lock"


class DirectoryLocked(RuntimeError):
    """Another process holds the directory's lock; the message names it and its PID."""


class StopRequested(BaseException):
    """A SIGTERM or SIGINT asked the run to stop (a BaseException, like KeyboardInterrupt, so
    no `except Exception` swallows it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum


class Diverged(RuntimeError):
    """Training diverged; the message names the model, member, task and epoch."""


@contextlib.contextmanager
def exclusive(
    directory: str | os.PathLike,
    *,
    what: str = "a run",
    wait: Callable[[str], None] | None = None,
) -> Iterator[Path]:
    """Hold the lock of `directory` (created if missing) while the block runs; `what` names
    the holder in the refusal ("a run", "a collection"). With `wait`, a held lock is not a
    refusal: `wait` gets one line naming the holder, then this blocks until it is free."""
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_FILE
    handle = open(path, "a+")
    try:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            if wait is not None:
                wait(
                    f"{directory} is in use by {what} of another process (PID {holder}): waiting for it"
                )
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
            else:
                raise DirectoryLocked(
                    f"{directory} is in use by {what} of another process (PID {holder}); wait "
                    "for it to finish, or use another directory"
                ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        yield directory
    finally:
        handle.close()  # closing drops the lock


# ---- stop requests ---------------------------------------------------------------------------

_requested: list[int] = []  # the signals received so far (the handlers' only state)


def _handle(signum: int, frame) -> None:
    _requested.append(signum)
    if len(_requested) > 1:  # asked twice: stop now
        raise StopRequested(signum)


def install_stop_handlers() -> Callable[[], None]:
    """Turn SIGTERM and SIGINT into stop requests (call once, from the entry point); returns a
    function that puts the previous handlers back and forgets the requests."""
    _requested.clear()
    previous = {s: signal.signal(s, _handle) for s in (signal.SIGTERM, signal.SIGINT)}

    def uninstall() -> None:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _requested.clear()

    return uninstall


def check_stop() -> None:
    """Raise `StopRequested` if a stop was asked for (call at a safe point)."""
    if _requested:
        raise StopRequested(_requested[0])


# ---- divergence ------------------------------------------------------------------------------


def finite_per_member(tree) -> jax.Array:
    """(members,) bool: every value of a member-stacked pytree is finite (pure: the loop's
    builder jits it)."""
    leaves = [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in jax.tree.leaves(tree)]
    return jnp.stack(leaves).all(axis=0)


def all_finite(tree) -> bool:
    """Every value of a pytree is finite."""
    return all(bool(np.isfinite(np.asarray(x)).all()) for x in jax.tree.leaves(tree))
