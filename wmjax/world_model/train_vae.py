"""V's training: a jitted Adam step, the fixed test-set evaluation, and early stopping with a
checkpoint after every epoch (resumable) (design §2). Encoding rollouts by V is
`wmjax.world_model.encode`.

Compiled entry points, each made once by a factory and closed over the module and optimizer:
`make_vae_train_step`, `make_vae_eval_step` and the encoder (`make_vae_encoder`);
`make_vae_programs` builds all of them once for a run and is passed to what needs them. Frames
cross the jit boundary as uint8 (B, 64, 64, 3) and become floats in [0, 1] inside. Shape
legend: B batch, T time (frames of one rollout), L latent dims.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wmjax.infra.checkpoint import restore_latest_verified, save_checkpoint
from wmjax.infra.guards import Diverged, all_finite, check_stop
from wmjax.infra.hardware import concrete_patch_products
from wmjax.infra.progress import progress_bar, progress_write
from wmjax.infra.rng import Domain, VaeStream, named_key, named_rng
from wmjax.infra.tracking import Tracker, vae_epoch_scalars
from wmjax.models.losses import chained_vae_loss, make_vae_loss
from wmjax.models.vae import (
    VAE,
    from_training_layout,
    init_vae_params,
    to_training_layout,
    to_unit_float,
)
from wmjax.world_model.encode import make_vae_encoder

CHECKPOINT_SUBDIR = "vae"
_PROGRESS_EVERY = 20  # steps between progress-bar updates (each one waits for the device)


class FrameSource(Protocol):
    """All training frames, uint8 (N, 64, 64, 3), read by an index array (a numpy array or
    memmap qualifies; a dataset may implement these two methods over its shards)."""

    def __len__(self) -> int: ...

    def __getitem__(self, indices: np.ndarray) -> np.ndarray: ...


class VAETrainState(NamedTuple):
    """Everything V's training updates: parameters, Adam state, step count, PRNG key."""

    params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array


class VAETrainResult(NamedTuple):
    """What `train_vae` returns: the best parameters (lowest test loss) and the run's record."""

    params: Any
    best_test_loss: float
    best_epoch: int
    epochs: int
    history: list[dict]


def kl_tolerance_of(cfg: Any) -> float | None:
    """The KL floor of a `VAEConfig`: kl_tolerance_per_dim · latent_dim, or None when off."""
    return cfg.kl_tolerance_per_dim * cfg.latent_dim if cfg.kl_tolerance else None


def make_vae(cfg: Any, compute_dtype: str = "float32") -> VAE:
    """The V module of a `VAEConfig` (latent size, formulation, patch products) computing in
    `compute_dtype` (`precision.compute_dtype`, `wmjax.models.precision`)."""
    return VAE(
        latent_dim=cfg.latent_dim,
        formulation=cfg.formulation,
        compute_dtype=compute_dtype,
        patches=concrete_patch_products(cfg.patch_products),
    )


def make_vae_optimizer(learning_rate: float = 1e-4) -> optax.GradientTransformation:
    """V's optimizer: Adam (design §2; lr 1e-4 is the (choice) default, `VAEConfig.learning_rate`)."""
    return optax.adam(learning_rate)


def init_vae_train_state(
    model: VAE, optimizer: optax.GradientTransformation, key: jax.Array
) -> VAETrainState:
    """Fresh parameters and optimizer state in Ha's layout (what checkpoints hold; the train
    step takes `training_state` of it); `key` (a raw uint32 PRNGKey) seeds both."""
    init_key, train_key = jax.random.split(key)
    params = init_vae_params(model, init_key)
    opt_state = jax.jit(optimizer.init)(params)  # one compile, not one per leaf shape
    return VAETrainState(params, opt_state, jnp.zeros((), jnp.int32), train_key)


def _training_model(model: VAE) -> VAE:
    """The module V's train step applies: the fast formulation in its training layout."""
    return model.clone(training_layout=True) if model.formulation == "fast" else model


def _relayout(model: VAE, tree: Any, fn: Callable[[Any], Any]) -> Any:
    return fn(tree) if model.formulation == "fast" else tree


def training_state(model: VAE, state: VAETrainState) -> VAETrainState:
    """`state` (Ha's layout) with its parameters and Adam's moments in the layout the train
    step reads (`wmjax.models.vae.to_training_layout`; the plain formulation keeps Ha's)."""
    return _relayout(model, state, to_training_layout)


def stored_state(model: VAE, state: VAETrainState) -> VAETrainState:
    """The inverse of `training_state`: Ha's layout, as checkpoints and V's users hold it."""
    return _relayout(model, state, from_training_layout)


ENCODER_CHAIN_ROWS = 4
"""Images per encoder chain in V's train step with XLA's convolutions. On the AMD Zen 3 the
encoder in 8 chains of 4 made the step 1.06-1.07× as fast as in the decoder's 2 chains of 16
(other chain sizes 0.91-1.03×). With patch products it was not faster (0.98-0.99×), so there
the encoder keeps the decoder's chains (docs/timings.md)."""


def _encoder_chunks(model: VAE, batch: int, batch_chunks: int) -> int | None:
    """The encoder's chains of V's train step (`chained_vae_loss`; None: the decoder's)."""
    if model.patches or batch_chunks <= 1 or batch % (batch_chunks * ENCODER_CHAIN_ROWS):
        return None
    return batch // ENCODER_CHAIN_ROWS


def make_vae_train_step(
    model: VAE,
    optimizer: optax.GradientTransformation,
    kl_tolerance: float | None,
    *,
    batch_chunks: int = 2,
    encoder_chunks: int | None = None,
) -> Callable[[VAETrainState, jax.Array], tuple[VAETrainState, dict[str, jax.Array]]]:
    """`jax.jit`ted `(state, frames (B, 64, 64, 3) uint8) -> (state, {"loss", "reconstruction",
    "kl"})`: one Adam step on `vae_loss` with ε drawn from a split of `state.key`. The state is
    in the training layout (`training_state`); the numbers are those of Ha's layout.

    The batch loss is computed in `batch_chunks` half/quarter-batch chains
    (`wmjax.models.losses.chained_vae_loss`; the same loss and gradient), the encoder in
    `encoder_chunks` (None: `_encoder_chunks`).
    The input state is donated: do not use it after the call.
    """
    model = _training_model(model)

    def chunked_loss(
        params: Any, images: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        encoder = encoder_chunks or _encoder_chunks(model, images.shape[0], batch_chunks)
        return chained_vae_loss(model, kl_tolerance, params, images, key, batch_chunks, encoder)

    def step(state: VAETrainState, frames: jax.Array) -> tuple[VAETrainState, dict[str, jax.Array]]:
        key, sample_key = jax.random.split(state.key)
        grad_fn = jax.value_and_grad(chunked_loss, has_aux=True)
        (loss, aux), grads = grad_fn(state.params, to_unit_float(frames), sample_key)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return VAETrainState(params, opt_state, state.step + 1, key), {"loss": loss, **aux}

    return jax.jit(step, donate_argnums=0)


def make_vae_eval_step(
    model: VAE, kl_tolerance: float | None
) -> Callable[[Any, jax.Array, jax.Array, jax.Array], dict[str, jax.Array]]:
    """`jax.jit`ted `(params, frames (B, 64, 64, 3) uint8, weights (B,), key, index) -> sums`:
    the weighted sums over the batch of the loss, reconstruction and KL, and of the weights
    ("count"); weight 0 marks a padded row; ε is drawn from fold_in(key, index)."""
    loss_fn = make_vae_loss(model, kl_tolerance)

    def eval_step(
        params: Any, frames: jax.Array, weights: jax.Array, key: jax.Array, index: jax.Array
    ) -> dict[str, jax.Array]:
        sample_key = jax.random.fold_in(key, index)
        loss, aux = loss_fn(params, to_unit_float(frames), sample_key, weights)
        count = jnp.sum(weights)
        sums = {"loss": loss * count, **{name: value * count for name, value in aux.items()}}
        return {**sums, "count": count}

    return jax.jit(eval_step)


def _padded_batches(frames: np.ndarray, batch_size: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(frames, weights) batches of exactly `batch_size` rows; the last one zero-padded."""
    for start in range(0, len(frames), batch_size):
        batch = np.asarray(frames[start : start + batch_size])
        weights = np.ones(batch_size, np.float32)
        if len(batch) < batch_size:
            weights[len(batch) :] = 0.0
            padding = np.zeros((batch_size - len(batch), *batch.shape[1:]), batch.dtype)
            batch = np.concatenate([batch, padding])
        yield batch, weights


def evaluate_vae(
    eval_step: Callable,
    params: Any,
    test_frames: np.ndarray,
    key: jax.Array,
    batch_size: int = 256,
) -> dict[str, float]:
    """Mean loss, reconstruction and KL over `test_frames` (uint8 (N, 64, 64, 3)), in fixed-size
    batches; batch i draws ε from fold_in(key, i), so the same key scores identical targets."""
    batch_sums = [
        eval_step(params, batch, weights, key, np.int32(index))
        for index, (batch, weights) in enumerate(_padded_batches(test_frames, batch_size))
    ]
    host = jax.device_get(batch_sums)
    totals = {name: float(np.sum([sums[name] for sums in host])) for name in host[0]}
    count = totals.pop("count")
    return {name: value / count for name, value in totals.items()}


def _epoch_indices(
    num_frames: int, steps: int, batch_size: int, seed: int, epoch: int
) -> np.ndarray:
    """(steps, B) uniform random frame indices of one epoch, fixed by (seed, epoch); each row
    sorted (friendlier to memmaps; a batch is a set)."""
    rng = named_rng(seed, Domain.VAE, VaeStream.EPOCH_BATCHES, epoch)
    return np.sort(rng.integers(0, num_frames, size=(steps, batch_size)), axis=1)


def _fixed_test_subset(test_frames: np.ndarray, test_samples: int | None, seed: int) -> np.ndarray:
    """At most `test_samples` test frames, a fixed (seeded) subset in the original order."""
    if test_samples is None or len(test_frames) <= test_samples:
        return np.asarray(test_frames)
    rng = named_rng(seed, Domain.VAE, VaeStream.TEST_SUBSET)
    return np.asarray(
        test_frames[np.sort(rng.choice(len(test_frames), test_samples, replace=False))]
    )


def _config_record(cfg: Any) -> dict:
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(vars(cfg))


def _host_copy(tree: Any) -> Any:
    """A host (numpy) copy: the train step donates its input, so kept parameters must not
    alias it; a host copy also costs no compilation."""
    return jax.tree.map(np.array, jax.device_get(tree))


class VAEPrograms(NamedTuple):
    """V's module, optimizer and compiled entry points for one `VAEConfig`."""

    model: VAE
    optimizer: optax.GradientTransformation
    train_step: Callable
    eval_step: Callable
    encoder: Callable


def make_vae_programs(cfg: Any, compute_dtype: str = "float32") -> VAEPrograms:
    """Build V (computing in `compute_dtype`), Adam and every jitted program of V once (pass
    the result to `train_vae` and `wmjax.world_model.encode.encode_dataset`, so a run compiles
    each once)."""
    model = make_vae(cfg, compute_dtype)
    optimizer = make_vae_optimizer(cfg.learning_rate)
    kl_tolerance = kl_tolerance_of(cfg)
    return VAEPrograms(
        model,
        optimizer,
        make_vae_train_step(model, optimizer, kl_tolerance),
        make_vae_eval_step(model, kl_tolerance),
        make_vae_encoder(model),
    )


def _fresh_record() -> dict:
    """The training record before the first epoch (checkpointed with the state)."""
    return {
        "epoch": 0,
        "best_test_loss": math.inf,
        "best_epoch": 0,
        "epochs_without_improvement": 0,
        "history": [],
    }


def _start_or_resume(
    programs: VAEPrograms, checkpoint_dir: Path, seed: int
) -> tuple[VAETrainState, Any, dict]:
    """(train state in the training layout, best parameters, record): fresh from `seed`, or
    from the last checkpoint in `checkpoint_dir` that verifies."""
    key = named_key(seed, Domain.VAE, VaeStream.INIT)
    state = init_vae_train_state(programs.model, programs.optimizer, key)
    best_params = _host_copy(state.params)
    record = _fresh_record()
    template = {"state": state, "best_params": best_params}
    resumed = restore_latest_verified(checkpoint_dir, template, warn=progress_write)
    if resumed is not None:
        _, restored, metadata = resumed
        state, best_params = restored["state"], restored["best_params"]
        record = {name: metadata[name] for name in record}
        record["best_test_loss"] = float(record["best_test_loss"])
    # restored arrays are committed to a device, fresh ones are not: commit both alike so the
    # train step compiles once either way
    state = training_state(programs.model, state)
    state = jax.device_put(state, jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))
    return state, best_params, record


def _should_stop(cfg: Any, record: dict) -> bool:
    """Out of epochs or of patience, by the current config (so a finished run can be extended)."""
    out_of_epochs = cfg.max_epochs is not None and record["epoch"] >= cfg.max_epochs
    return out_of_epochs or record["epochs_without_improvement"] >= cfg.patience


def _train_epoch(
    train_step: Callable,
    state: VAETrainState,
    frames_source: FrameSource,
    indices: np.ndarray,
    *,
    label: str,
    progress: bool,
) -> tuple[VAETrainState, list[jax.Array], float]:
    """One train step per row of `indices` (steps, B); returns the state, the steps' losses (on
    the device) and the images per second after the first step (which may compile)."""
    steps, batch_size = indices.shape
    bar = progress_bar(steps, label, enabled=progress, leave=False)
    train_losses = []
    for step_index, batch_indices in enumerate(indices):
        frames = np.asarray(frames_source[batch_indices])
        state, metrics = train_step(state, frames)
        train_losses.append(metrics["loss"])
        done = step_index + 1
        if done == 1:  # the clock starts after the first step (a compile, the first time)
            jax.block_until_ready(metrics)
            start = time.perf_counter()
        if done % _PROGRESS_EVERY == 0 or done == steps:
            loss = float(metrics["loss"])  # waits for the device: bounds the queue
            elapsed = max(time.perf_counter() - start, 1e-9)
            bar.set_postfix(
                loss=f"{loss:.1f}", images_per_s=f"{(done - 1) * batch_size / elapsed:.0f}"
            )
            bar.update(done - bar.n)
    bar.close()
    elapsed = max(time.perf_counter() - start, 1e-9)
    return state, train_losses, (steps - 1) * batch_size / elapsed


def _check_finite(epoch: int, train_loss: float, test_loss: float, params: Any) -> None:
    """Raise `Diverged` when a loss or a parameter of the epoch is not finite."""
    if not (math.isfinite(train_loss) and math.isfinite(test_loss)) or not all_finite(params):
        raise Diverged(
            f"V diverged: epoch {epoch}: train loss {train_loss:.3g}, test loss "
            f"{test_loss:.3g} (non-finite loss or parameters); the last good checkpoint "
            "is kept"
        )


def _record_epoch(
    cfg: Any, record: dict, epoch: int, train_loss: float, test: dict, images_per_s: float
) -> bool:
    """Add the epoch to `record` (early stopping's counters and the history); True when its
    test loss is a new best by more than `cfg.min_delta`."""
    improved = test["loss"] < record["best_test_loss"] - cfg.min_delta
    if improved:
        record.update(best_test_loss=test["loss"], best_epoch=epoch, epochs_without_improvement=0)
    else:
        record["epochs_without_improvement"] += 1
    record["epoch"] = epoch
    record["history"].append(
        {
            "epoch": epoch,
            "train_loss": train_loss,
            "test_loss": test["loss"],
            "test_reconstruction": test["reconstruction"],
            "test_kl": test["kl"],
            "images_per_s": images_per_s,
        }
    )
    return improved


def _run_epoch(
    cfg: Any,
    programs: VAEPrograms,
    state: VAETrainState,
    record: dict,
    frames_source: FrameSource,
    test_frames: np.ndarray,
    *,
    seed: int,
    progress: bool,
) -> tuple[VAETrainState, bool]:
    """The epoch after `record["epoch"]`: its train steps, the test loss (one fixed ε per test
    frame, from the seed), the divergence check and its row in `record`; returns the state and
    whether the test loss is a new best."""
    epoch = record["epoch"] + 1
    steps_per_epoch = cfg.epoch_samples // cfg.batch_size
    indices = _epoch_indices(len(frames_source), steps_per_epoch, cfg.batch_size, seed, epoch)
    state, train_losses, images_per_s = _train_epoch(
        programs.train_step,
        state,
        frames_source,
        indices,
        label=f"V epoch {epoch}",
        progress=progress,
    )
    test_key = named_key(seed, Domain.VAE, VaeStream.TEST_NOISE)
    params = _relayout(programs.model, state.params, from_training_layout)
    test = evaluate_vae(programs.eval_step, params, test_frames, test_key, cfg.test_batch)
    train_loss = float(np.mean(jax.device_get(train_losses)))
    _check_finite(epoch, train_loss, test["loss"], state.params)
    return state, _record_epoch(cfg, record, epoch, train_loss, test, images_per_s)


def _report_epoch(record: dict, improved: bool, *, progress: bool, tracker: Tracker | None) -> None:
    """The epoch's line (with `progress`) and its scalars to `tracker`, flushed."""
    row = record["history"][-1]
    if progress:
        progress_write(
            f"V epoch {row['epoch']}: train {row['train_loss']:.2f} "
            f"test {row['test_loss']:.2f} (recon {row['test_reconstruction']:.2f}, "
            f"kl {row['test_kl']:.2f}) {row['images_per_s']:.0f} images/s"
            + (" *" if improved else f" ({record['epochs_without_improvement']} w/o gain)")
        )
    if tracker is not None:
        tracker.scalars(vae_epoch_scalars(row), row["epoch"], axis="V/epoch")
        tracker.flush()


def train_vae(
    cfg: Any,
    frames_source: FrameSource,
    workdir: str | Path,
    *,
    test_frames: np.ndarray,
    seed: int = 0,
    progress: bool = True,
    programs: VAEPrograms | None = None,
    tracker: Tracker | None = None,
) -> VAETrainResult:
    """Train V on `frames_source` (all tasks' training frames, sampled uniformly: fully
    interleaved) with early stopping on the loss over a fixed subset of `test_frames`.

    `cfg` is a `wmjax.config.VAEConfig` (any object with its attribute names). An epoch is
    `cfg.epoch_samples // cfg.batch_size` steps. After each epoch the test loss (same objective
    as training, one fixed ε per test frame, in batches of `cfg.test_batch`) over a fixed
    seeded subset of `cfg.test_samples` test frames is computed; training stops when `cfg.patience`
    epochs in a row bring no decrease greater than `cfg.min_delta`, or after `cfg.max_epochs`.
    A checkpoint (train state, best parameters, history) is written to
    `workdir/vae/<epoch>` after every epoch, and a call with the same `workdir` resumes from
    the last one (an already finished run returns at once). Batch indices depend only on
    (seed, epoch), so a resumed run sees the batches an uninterrupted run would. `programs`
    (default: built here) come from `make_vae_programs(cfg)`. A `tracker` gets each epoch's
    losses (`wmjax.infra.tracking`), flushed before the epoch's checkpoint.
    """
    programs = make_vae_programs(cfg) if programs is None else programs
    checkpoint_dir = Path(workdir).absolute() / CHECKPOINT_SUBDIR
    test_frames = _fixed_test_subset(test_frames, cfg.test_samples, seed)
    if len(test_frames) == 0:
        raise ValueError("train_vae needs at least one test frame")
    state, best_params, record = _start_or_resume(programs, checkpoint_dir, seed)

    while not _should_stop(cfg, record):
        state, improved = _run_epoch(
            cfg, programs, state, record, frames_source, test_frames, seed=seed, progress=progress
        )
        stored = _host_copy(stored_state(programs.model, state))
        if improved:
            best_params = stored.params
        _report_epoch(record, improved, progress=progress, tracker=tracker)
        save_checkpoint(
            checkpoint_dir,
            record["epoch"],
            {"state": stored, "best_params": best_params},
            {**record, "config": _config_record(cfg)},
            max_to_keep=2,
        )
        check_stop()  # a safe point: this epoch is checkpointed

    return VAETrainResult(
        jax.device_put(best_params),
        record["best_test_loss"],
        record["best_epoch"],
        record["epoch"],
        record["history"],
    )
