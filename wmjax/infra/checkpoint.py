"""Checkpoints with orbax, plus an integrity manifest that makes steps atomic and tamper-evident.

Layout of a checkpoint directory (always used as an absolute path)::

    <directory>/<step>/                  orbax step: items `state` (the pytree) and `metadata` (JSON)
    <directory>/<step>.integrity.json    the manifest, written last

A step counts as complete only when its manifest exists. Orbax writes each step to a temporary
directory and renames it when done; the manifest is then written to a temporary file, fsynced
and renamed, so a kill -9 at any moment leaves either a complete step or one without a manifest,
which `latest_step` and `restore_checkpoint` ignore (and the next `save_checkpoint` of that step
replaces).

The manifest records the SHA-256 of the state's leaves (key path, dtype, shape and bytes of
every leaf, in tree order), the SHA-256 of the canonical metadata JSON, and the SHA-256 of every
file of the step. Orbax alone does not notice a flipped byte in a stored array; restoring
checks all three and raises `CheckpointCorruptError`, naming the file, on any mismatch.

PRNG keys: typed keys (`jax.random.key`) are stored as their raw uint32 key data and re-wrapped
on restore when the template holds a typed key; raw uint32 keys are plain arrays.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from wmjax.config.cli import interactive, keep_error_line_on
from wmjax.infra import distributed
from wmjax.infra.io import file_sha256, write_text_atomic

MANIFEST_SUFFIX = ".integrity.json"
FORMAT_VERSION = 1
_MANIFEST_RE = re.compile(r"^(\d+)" + re.escape(MANIFEST_SUFFIX) + r"$")


class CheckpointCorruptError(ValueError):
    """A stored checkpoint does not match the SHA-256 recorded when it was saved."""


# ---- helpers -----------------------------------------------------------------------------------


def restore_template(make: Callable[[], Any]) -> Any:
    """The pytree `make()` returns, as zeros of its shapes and dtypes, found without running
    `make` (`jax.eval_shape`): a template to restore into that costs no compile or init (a
    fresh V, M or C state compiles its initialisers: seconds per process). Not for typed keys."""
    return jax.tree.map(
        lambda leaf: jax.device_put(np.zeros(leaf.shape, leaf.dtype)), jax.eval_shape(make)
    )


def _is_typed_key(leaf: Any) -> bool:
    return hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _to_host(tree: Any) -> Any:
    """Every leaf as a numpy array; typed PRNG keys become their raw uint32 key data."""

    def convert(leaf: Any) -> np.ndarray:
        if _is_typed_key(leaf):
            leaf = jax.random.key_data(leaf)
        return np.asarray(jax.device_get(leaf))

    return jax.tree.map(convert, tree)


def _leaf_digests(host_tree: Any) -> dict[str, str]:
    """SHA-256 per leaf over (dtype, shape, bytes), keyed by the leaf's key path."""
    digests = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(host_tree)[0]:
        array = np.ascontiguousarray(leaf)
        digest = hashlib.sha256()
        digest.update(array.dtype.str.encode())
        digest.update(repr(array.shape).encode())
        digest.update(array.tobytes())
        digests[jax.tree_util.keystr(path)] = digest.hexdigest()
    return digests


def _state_digest(leaf_digests: dict[str, str]) -> str:
    """One SHA-256 over the tree structure (ordered key paths) and every leaf digest."""
    digest = hashlib.sha256()
    for path, leaf_hex in leaf_digests.items():
        digest.update(path.encode() + b"\0" + leaf_hex.encode() + b"\n")
    return digest.hexdigest()


def _canonical_json(metadata: dict) -> str:
    return json.dumps(metadata, sort_keys=True, separators=(",", ":"))


def _file_digests(step_dir: Path) -> dict[str, str]:
    return {
        str(path.relative_to(step_dir)): file_sha256(path)
        for path in sorted(step_dir.rglob("*"))
        if path.is_file()
    }


def _manifest_path(directory: Path, step: int) -> Path:
    return directory / f"{step}{MANIFEST_SUFFIX}"


def _complete_steps(directory: Path) -> list[int]:
    if not directory.is_dir():
        return []
    steps = []
    for entry in directory.iterdir():
        match = _MANIFEST_RE.match(entry.name)
        if match and (directory / match.group(1)).is_dir():
            steps.append(int(match.group(1)))
    return sorted(steps)


def _remove_step(directory: Path, step: int) -> None:
    """Manifest first, so an interrupted removal leaves an incomplete (ignored) step."""
    _manifest_path(directory, step).unlink(missing_ok=True)
    shutil.rmtree(directory / str(step), ignore_errors=True)
    for leftover in directory.glob(f"{step}.orbax-checkpoint-tmp*"):  # a save the disk cut short
        shutil.rmtree(leftover, ignore_errors=True)


def _abstract(host_tree: Any) -> Any:
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), host_tree
    )


def _match_template(template: Any, restored: Any) -> Any:
    """Give each restored leaf the kind of its template leaf (typed key, numpy, python scalar)."""

    def convert(template_leaf: Any, leaf: Any) -> Any:
        if _is_typed_key(template_leaf):
            return jax.random.wrap_key_data(leaf, impl=jax.random.key_impl(template_leaf))
        if isinstance(template_leaf, np.ndarray | np.generic):
            return np.asarray(leaf)
        if isinstance(template_leaf, bool | int | float):
            return type(template_leaf)(np.asarray(leaf).item())
        return leaf

    return jax.tree.map(convert, template, restored)


# ---- public API --------------------------------------------------------------------------------


def _checkpointer() -> ocp.Checkpointer:
    """Orbax's synchronous checkpointer of a step's two items (`state`, `metadata`). It writes
    the step folder a `CheckpointManager` writes, with the same files, in less time: no manager
    scanning the folder's steps, no background thread to join (docs/timings.md). In a run of several
    processes (`wmjax.infra.distributed`) one that only this process uses (orbax would otherwise
    wait for every process)."""
    processes = distributed.current()
    options = {}
    if processes.count > 1:
        options["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
            primary_host=processes.index, active_processes={processes.index}
        )
    return ocp.Checkpointer(ocp.CompositeCheckpointHandler(), **options)


# Orbax saves a checkpoint as one collective act of all of a run's processes (numpy arrays are
# written by process 0 only, process-local arrays are refused). In a run of several processes
# (`wmjax.infra.distributed`) each saves its own members at its own pace, so there a process writes
# its steps as `state.npz` + `metadata.json`, under the same manifest of SHA-256 digests.
LOCAL_STATE, LOCAL_METADATA = "state.npz", "metadata.json"


def _save_process_local(step_dir: Path, host_state: Any, metadata_json: str) -> None:
    """Write a step without orbax (several processes): into a temporary folder, fsynced, then
    renamed to `step_dir`."""
    tmp = step_dir.with_name(f"{step_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    leaves = jax.tree.leaves(host_state)
    for name, write in (
        (LOCAL_STATE, lambda h: np.savez(h, *leaves)),
        (LOCAL_METADATA, lambda h: h.write(metadata_json.encode())),
    ):
        with open(tmp / name, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
    os.replace(tmp, step_dir)


def _restore_process_local(step_dir: Path, host_template: Any) -> tuple[Any, dict]:
    with np.load(step_dir / LOCAL_STATE) as stored:
        leaves = [stored[f"arr_{i}"] for i in range(len(stored.files))]
    structure = jax.tree.structure(host_template)
    if len(leaves) != structure.num_leaves:
        raise ValueError(f"{len(leaves)} arrays stored, the state has {structure.num_leaves}")
    metadata = json.loads((step_dir / LOCAL_METADATA).read_text())
    return jax.tree.unflatten(structure, leaves), metadata


def latest_step(directory: str | os.PathLike) -> int | None:
    """The highest complete step in `directory`, or None when there is none (or no directory)."""
    steps = _complete_steps(Path(directory).absolute())
    return steps[-1] if steps else None


def save_checkpoint(
    directory: str | os.PathLike,
    step: int,
    state: Any,
    metadata: dict | None = None,
    *,
    max_to_keep: int | None = None,
) -> None:
    """Save `state` (any pytree of arrays) and JSON `metadata` as `step`, blocking until done.

    An incomplete leftover of the same step (a killed save) is replaced; a complete one raises
    FileExistsError. With `max_to_keep`, only the newest that many complete steps remain.
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    step = int(step)
    if _manifest_path(directory, step).exists() and (directory / str(step)).is_dir():
        raise FileExistsError(f"checkpoint step {step} already exists in {directory}")
    _remove_step(directory, step)

    host_state = _to_host(state)
    metadata = dict(metadata or {})
    metadata_json = _canonical_json(metadata)
    leaf_digests = _leaf_digests(host_state)

    if distributed.current().count > 1:
        _save_process_local(directory / str(step), host_state, metadata_json)
    else:
        try:
            _save_with_orbax(directory / str(step), host_state, metadata_json)
        except Exception as error:  # tensorstore's status errors are ValueErrors, not OSErrors
            raise as_os_error(error, directory / str(step)) from None

    manifest = {
        "format_version": FORMAT_VERSION,
        "step": step,
        "state_sha256": _state_digest(leaf_digests),
        "leaf_sha256": leaf_digests,
        "metadata_sha256": hashlib.sha256(metadata_json.encode()).hexdigest(),
        "files": _file_digests(directory / str(step)),
    }
    write_text_atomic(_manifest_path(directory, step), json.dumps(manifest, indent=1))

    if max_to_keep is not None:
        for old_step in _complete_steps(directory)[:-max_to_keep]:
            _remove_step(directory, old_step)


@contextlib.contextmanager
def _stderr_held() -> Iterator[None]:
    """Send fd 2 to a temporary file for the block: its text goes back to stderr when the block
    succeeds, and is dropped when it raises. orbax and tensorstore log a failed write from their
    threads (absl tracebacks, asyncio callbacks) before the error reaches the caller, which
    reports it in one line."""
    sys.stderr.flush()
    saved = os.dup(2)
    succeeded = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
            succeeded = True
        finally:
            sys.stderr.flush()
            if succeeded or interactive():
                os.dup2(saved, 2)
                held.seek(0)
                text = held.read()
                if text and succeeded:
                    os.write(2, text)
            else:
                # the failed save's threads go on printing (tensorstore's callbacks into
                # orbax's closed event loop): fd 2 stays a sink until the process ends, and
                # the entry point's one line goes to the terminal's stderr
                keep_error_line_on(os.dup(saved))
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 2)
                os.close(devnull)
            os.close(saved)


def _save_with_orbax(step_dir: Path, host_state: Any, metadata_json: str) -> None:
    with _stderr_held():
        _orbax_save(step_dir, host_state, metadata_json)


def _orbax_save(step_dir: Path, host_state: Any, metadata_json: str) -> None:
    """Write `step_dir` (the checkpointer saves or raises; there is no declined save)."""
    checkpointer = _checkpointer()
    try:
        checkpointer.save(
            step_dir,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(host_state),
                metadata=ocp.args.JsonSave(json.loads(metadata_json)),
            ),
            force=True,
        )
    finally:
        checkpointer.close()


STATUS_ERRNO = {
    "RESOURCE_EXHAUSTED": errno.ENOSPC,
    "No space left on device": errno.ENOSPC,
    "PERMISSION_DENIED": errno.EACCES,
    "Permission denied": errno.EACCES,
    "Read-only file system": errno.EROFS,
    "NOT_FOUND": errno.ENOENT,
}
"""Words of tensorstore's (absl) status errors and their OS error numbers."""


def as_os_error(error: BaseException, path: Path) -> OSError:
    """`error` of a checkpoint library as the OSError it stands for (naming `path`), so the
    entry point reports it in one line like any other write error."""
    if isinstance(error, OSError):
        return error if error.filename else OSError(error.errno, error.strerror, str(path))
    text = str(error)
    for word, number in STATUS_ERRNO.items():
        if word in text:
            return OSError(number, os.strerror(number), str(path))
    return OSError(errno.EIO, f"the checkpoint library failed: {_one_line(error)}", str(path))


def _read_manifest(manifest_path: Path) -> dict:
    try:
        return json.loads(manifest_path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointCorruptError(f"unreadable manifest {manifest_path}: {error}") from error


def _verify_files(step_dir: Path, recorded_files: dict[str, str]) -> None:
    """Every stored file is byte-identical to what was written."""
    for relative, recorded in recorded_files.items():
        path = step_dir / relative
        if not path.is_file():
            raise CheckpointCorruptError(f"checkpoint file {path} is missing")
        if file_sha256(path) != recorded:
            raise CheckpointCorruptError(f"checkpoint file {path} does not match its SHA-256")


def _decode_step(directory: Path, step: int, host_template: Any) -> tuple[Any, Any]:
    """(state, metadata) of `step` as stored (by orbax, or by one of several processes)."""
    step_dir = directory / str(step)
    try:
        if (step_dir / LOCAL_STATE).exists():  # saved by one of several processes
            return _restore_process_local(step_dir, host_template)
        checkpointer = _checkpointer()
        try:
            restored = checkpointer.restore(
                step_dir,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(_abstract(host_template)),
                    metadata=ocp.args.JsonRestore(),
                ),
            )
        finally:
            checkpointer.close()
        return restored.state, restored.metadata
    except Exception as error:  # tensorstore/orbax/numpy decoding errors
        raise CheckpointCorruptError(f"cannot decode checkpoint {step_dir}: {error}") from error


def _verify_decoded(step_dir: Path, manifest: dict, state: Any, metadata: dict) -> None:
    """The decoded state and metadata match the digests taken before saving."""
    leaf_digests = _leaf_digests(_to_host(state))
    if _state_digest(leaf_digests) != manifest["state_sha256"]:
        bad = [p for p, h in leaf_digests.items() if manifest["leaf_sha256"].get(p) != h]
        raise CheckpointCorruptError(
            f"state in {step_dir / 'state'} does not match its SHA-256 (leaves: {bad or 'structure'})"
        )
    if (
        hashlib.sha256(_canonical_json(metadata).encode()).hexdigest()
        != manifest["metadata_sha256"]
    ):
        raise CheckpointCorruptError(
            f"metadata in {step_dir / 'metadata'} does not match its SHA-256"
        )


def restore_checkpoint(
    directory: str | os.PathLike, template: Any, step: int | None = None
) -> tuple[int, Any, dict] | None:
    """Restore (step, state, metadata) shaped like `template`; the latest complete step when
    `step` is None. Returns None when no complete step exists (or the directory is missing).
    Raises CheckpointCorruptError when a stored file, the state or the metadata does not match
    its recorded SHA-256, or orbax cannot decode what is stored."""
    directory = Path(directory).absolute()
    if step is None:
        step = latest_step(directory)
        if step is None:
            return None
    step = int(step)
    manifest_path = _manifest_path(directory, step)
    step_dir = directory / str(step)
    if not manifest_path.exists() or not step_dir.is_dir():
        return None
    manifest = _read_manifest(manifest_path)
    _verify_files(step_dir, manifest["files"])
    state, metadata = _decode_step(directory, step, _to_host(template))
    metadata = dict(metadata or {})
    _verify_decoded(step_dir, manifest, state, metadata)
    return step, _match_template(template, state), metadata


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


def move_aside(directory: str | os.PathLike, step: int) -> Path:
    """Move a (damaged) step and its manifest out of `directory`, into the sibling folder
    `<directory>.damaged/`, kept for inspection; returns where the step went."""
    directory = Path(directory).absolute()
    aside = directory.parent / f"{directory.name}.damaged"
    aside.mkdir(parents=True, exist_ok=True)
    name, k = str(step), 1
    while (aside / name).exists() or (aside / f"{name}{MANIFEST_SUFFIX}").exists():
        name, k = f"{step}.{k}", k + 1
    manifest = _manifest_path(directory, step)
    if manifest.exists():
        os.replace(
            manifest, aside / f"{name}{MANIFEST_SUFFIX}"
        )  # first: the step is now incomplete
    if (directory / str(step)).exists():
        os.replace(directory / str(step), aside / name)
    return aside / name


def restore_latest_verified(
    directory: str | os.PathLike, template: Any, *, warn: Callable[[str], None] = print
) -> tuple[int, Any, dict] | None:
    """`restore_checkpoint` of the newest step that verifies. A damaged newer step is named in
    one `warn` line and moved aside (`move_aside`); the step before it is tried next. None
    when there is no complete step; CheckpointCorruptError (one line, what to delete) when
    steps exist but none verifies."""
    directory = Path(directory).absolute()
    moved: list[Path] = []
    for step in reversed(_complete_steps(directory)):
        try:
            return restore_checkpoint(directory, template, step)
        except CheckpointCorruptError as error:
            moved.append(move_aside(directory, step))
            warn(
                f"warning: {_one_line(error)}; moved step {step} to {moved[-1]}, trying the "
                "step before it"
            )
    if moved:
        raise CheckpointCorruptError(
            f"no checkpoint in {directory} verifies (the damaged steps are in {moved[0].parent}); "
            f"delete {directory} to redo this stage from its start"
        )
    return None


def restore_or_move_aside(
    directory: str | os.PathLike,
    template: Any,
    step: int,
    *,
    warn: Callable[[str], None] = print,
) -> tuple[int, Any, dict] | None:
    """`restore_checkpoint` of `step`, or None (with one `warn` line, the step moved aside)
    when it is damaged; None too when it does not exist."""
    try:
        return restore_checkpoint(directory, template, step)
    except CheckpointCorruptError as error:
        target = move_aside(directory, step)
        warn(f"warning: {_one_line(error)}; moved it to {target}")
        return None
