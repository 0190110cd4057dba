"""V's training: a jitted Adam step, the fixed test-set evaluation, early stopping with a
checkpoint after every epoch (resumable), and encoding rollouts to (μ, log σ²) (SPEC §2).

Compiled entry points, each made once by a factory and closed over the module and optimizer:
`make_vae_train_step`, `make_vae_eval_step`, `make_vae_encoder`; `make_vae_programs` builds
all of them once for a run and is passed to what needs them. Frames cross the jit boundary
as uint8 (B, 64, 64, 3) and become floats in [0, 1] inside. Shape legend: B batch, T time
(frames of one rollout), L latent dims.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wmjax.infra.checkpoint import restore_latest_verified, save_checkpoint
from wmjax.infra.guards import Diverged, all_finite, check_stop
from wmjax.infra.progress import progress_bar, progress_write
from wmjax.infra.rng import Domain, VaeStream, named_key, named_rng
from wmjax.infra.tracking import Tracker, vae_epoch_scalars
from wmjax.models.losses import make_vae_loss
from wmjax.models.vae import IMAGE_SHAPE, VAE, init_vae_params, to_unit_float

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
    """The V module of a `VAEConfig` (latent size and formulation) computing in `compute_dtype`
    (`precision.compute_dtype`, `wmjax.models.precision`)."""
    return VAE(latent_dim=cfg.latent_dim, formulation=cfg.formulation, compute_dtype=compute_dtype)


def make_vae_optimizer(learning_rate: float = 1e-4) -> optax.GradientTransformation:
    """V's optimizer: Adam (SPEC §2; lr 1e-4 is the [decision] default, `VAEConfig.learning_rate`)."""
    return optax.adam(learning_rate)


def init_vae_train_state(
    model: VAE, optimizer: optax.GradientTransformation, key: jax.Array
) -> VAETrainState:
    """Fresh parameters and optimizer state; `key` (a raw uint32 PRNGKey) seeds both."""
    init_key, train_key = jax.random.split(key)
    params = init_vae_params(model, init_key)
    opt_state = jax.jit(optimizer.init)(params)  # one compile, not one per leaf shape
    return VAETrainState(params, opt_state, jnp.zeros((), jnp.int32), train_key)


def mean_over_chunks(
    loss_fn: Callable, params: Any, images: jax.Array, key: jax.Array, chunks: int
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`loss_fn(params, images, key) -> (loss, aux)`, a batch mean, as the mean over `chunks`
    equal slices of the batch (chunk i draws from fold_in(key, i)): the same loss and gradient,
    computed as independent chains. Falls back to one chunk when B is not divisible."""
    if chunks <= 1 or images.shape[0] % chunks:
        return loss_fn(params, images, key)
    parts = [
        loss_fn(params, part, jax.random.fold_in(key, index))
        for index, part in enumerate(jnp.split(images, chunks))
    ]
    return jax.tree.map(lambda *values: sum(values) / chunks, *parts)


def make_vae_train_step(
    model: VAE,
    optimizer: optax.GradientTransformation,
    kl_tolerance: float | None,
    *,
    batch_chunks: int = 2,
) -> Callable[[VAETrainState, jax.Array], tuple[VAETrainState, dict[str, jax.Array]]]:
    """`jax.jit`ted `(state, frames (B, 64, 64, 3) uint8) -> (state, {"loss", "reconstruction",
    "kl"})`: one Adam step on `vae_loss` with ε drawn from a split of `state.key`.

    The batch loss is computed as `batch_chunks` independent half/quarter-batch chains
    (`mean_over_chunks`; same loss and gradient): XLA's CPU runtime runs them concurrently and
    their activations stay in cache, measured ~10-20% faster on 2 cores than one chain.
    The input state is donated: do not use it after the call.
    """
    loss_fn = make_vae_loss(model, kl_tolerance)

    def chunked_loss(
        params: Any, images: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        return mean_over_chunks(loss_fn, params, images, key, batch_chunks)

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
    the result to `train_vae` and `encode_dataset`, so a run compiles each once)."""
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
    as training, one fixed ε per test frame, in batches of `cfg.encode_batch`) over a fixed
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
    model, optimizer = programs.model, programs.optimizer
    train_step, eval_step = programs.train_step, programs.eval_step
    checkpoint_dir = Path(workdir).absolute() / CHECKPOINT_SUBDIR
    test_frames = _fixed_test_subset(test_frames, cfg.test_samples, seed)
    if len(test_frames) == 0:
        raise ValueError("train_vae needs at least one test frame")
    num_frames = len(frames_source)
    steps_per_epoch = cfg.epoch_samples // cfg.batch_size
    test_key = named_key(seed, Domain.VAE, VaeStream.TEST_NOISE)

    state = init_vae_train_state(model, optimizer, named_key(seed, Domain.VAE, VaeStream.INIT))
    best_params = _host_copy(state.params)
    record = {
        "epoch": 0,
        "best_test_loss": math.inf,
        "best_epoch": 0,
        "epochs_without_improvement": 0,
        "history": [],
    }
    template = {"state": state, "best_params": best_params}
    resumed = restore_latest_verified(checkpoint_dir, template, warn=progress_write)
    if resumed is not None:
        _, restored, metadata = resumed
        state, best_params = restored["state"], restored["best_params"]
        record = {name: metadata[name] for name in record}
        record["best_test_loss"] = float(record["best_test_loss"])
    # restored arrays are committed to a device, fresh ones are not: commit both alike so the
    # train step compiles once either way
    state = jax.device_put(state, jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))

    def should_stop() -> bool:  # from the current config, so a finished run can be extended
        out_of_epochs = cfg.max_epochs is not None and record["epoch"] >= cfg.max_epochs
        return out_of_epochs or record["epochs_without_improvement"] >= cfg.patience

    epoch = record["epoch"]
    while not should_stop():
        epoch += 1
        indices = _epoch_indices(num_frames, steps_per_epoch, cfg.batch_size, seed, epoch)
        bar = progress_bar(steps_per_epoch, f"V epoch {epoch}", enabled=progress, leave=False)
        train_losses = []
        for step_index, batch_indices in enumerate(indices):
            frames = np.asarray(frames_source[batch_indices])
            state, metrics = train_step(state, frames)
            train_losses.append(metrics["loss"])
            done = step_index + 1
            if done == 1:  # the clock starts after the first step (a compile, the first time)
                jax.block_until_ready(metrics)
                start = time.perf_counter()
            if done % _PROGRESS_EVERY == 0 or done == steps_per_epoch:
                loss = float(metrics["loss"])  # waits for the device: bounds the queue
                elapsed = max(time.perf_counter() - start, 1e-9)
                bar.set_postfix(
                    loss=f"{loss:.1f}", images_per_s=f"{(done - 1) * cfg.batch_size / elapsed:.0f}"
                )
                bar.update(done - bar.n)
        bar.close()
        elapsed = max(time.perf_counter() - start, 1e-9)
        images_per_s = (steps_per_epoch - 1) * cfg.batch_size / elapsed

        test = evaluate_vae(eval_step, state.params, test_frames, test_key, cfg.encode_batch)
        train_loss = float(np.mean(jax.device_get(train_losses)))
        if not (math.isfinite(train_loss) and math.isfinite(test["loss"])) or not all_finite(
            state.params
        ):
            raise Diverged(
                f"V diverged: epoch {epoch}: train loss {train_loss:.3g}, test loss "
                f"{test['loss']:.3g} (non-finite loss or parameters); the last good checkpoint "
                "is kept"
            )
        improved = test["loss"] < record["best_test_loss"] - cfg.min_delta
        if improved:
            best_params = _host_copy(state.params)
            record.update(
                best_test_loss=test["loss"], best_epoch=epoch, epochs_without_improvement=0
            )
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
        if progress:
            progress_write(
                f"V epoch {epoch}: train {record['history'][-1]['train_loss']:.2f} "
                f"test {test['loss']:.2f} (recon {test['reconstruction']:.2f}, kl {test['kl']:.2f}) "
                f"{images_per_s:.0f} images/s"
                + (" *" if improved else f" ({record['epochs_without_improvement']} w/o gain)")
            )
        if tracker is not None:
            tracker.scalars(vae_epoch_scalars(record["history"][-1]), epoch, axis="V/epoch")
            tracker.flush()
        save_checkpoint(
            checkpoint_dir,
            epoch,
            {"state": state, "best_params": best_params},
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


# ---- encoding ---------------------------------------------------------------------------------


def make_vae_encoder(model: VAE) -> Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]:
    """`jax.jit`ted `(params, frames (B, 64, 64, 3) uint8) -> (μ, log σ²)`, each (B, L) float16."""

    def encode(params: Any, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        mu, logvar = model.apply(params, to_unit_float(frames), method=VAE.encode)
        return mu.astype(jnp.float16), logvar.astype(jnp.float16)

    return jax.jit(encode)


def encode_dataset(
    params: Any,
    rollout_frames: Iterable[np.ndarray],
    *,
    model: VAE,
    batch_size: int = 256,
    encoder: Callable | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Encode each rollout's uint8 frames (T, 64, 64, 3) to (μ, log σ²), each (T, L) float16.

    A generator, one result per input rollout, in order. Frames of consecutive rollouts are
    packed into batches of exactly `batch_size` (the last one zero-padded), so the jitted
    encoder compiles once and memory stays bounded by a few batches plus one rollout.
    Pass `encoder` (from `make_vae_encoder`) to reuse a compiled encoder across calls.
    Values are stored as float16 (about 3 significant digits, ample for sampling z).
    """
    encode = encoder if encoder is not None else make_vae_encoder(model)
    pending_frames: list[np.ndarray] = []  # frames waiting for a full batch
    pending_count = 0
    owners: list[
        list
    ] = []  # per unfinished rollout: [frames left to encode, mu parts, logvar parts]

    def run_batch(frames: np.ndarray) -> None:
        valid = len(frames)
        if valid < batch_size:
            padding = np.zeros((batch_size - valid, *frames.shape[1:]), np.uint8)
            frames = np.concatenate([frames, padding])
        mu, logvar = jax.device_get(encode(params, frames))
        offset = 0
        for owner in owners:  # hand the rows to the rollouts they came from, oldest first
            if offset == valid:
                break
            take = min(owner[0], valid - offset)
            if take:
                owner[1].append(mu[offset : offset + take])
                owner[2].append(logvar[offset : offset + take])
                owner[0] -= take
                offset += take

    def finished() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        while owners and owners[0][0] == 0:
            _, mus, logvars = owners.pop(0)
            latent = (0, model.latent_dim)
            yield (
                np.concatenate(mus) if mus else np.zeros(latent, np.float16),
                np.concatenate(logvars) if logvars else np.zeros(latent, np.float16),
            )

    for frames in rollout_frames:
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[1:] != IMAGE_SHAPE or frames.dtype != np.uint8:
            raise ValueError(
                f"expected uint8 frames (T, 64, 64, 3), got {frames.dtype} {frames.shape}"
            )
        owners.append([len(frames), [], []])
        pending_frames.append(frames)
        pending_count += len(frames)
        if pending_count >= batch_size:
            joined = np.concatenate(pending_frames)
            start = 0
            while pending_count - start >= batch_size:
                run_batch(joined[start : start + batch_size])
                start += batch_size
            pending_frames, pending_count = [joined[start:]], pending_count - start
        yield from finished()
    if pending_count:
        run_batch(np.concatenate(pending_frames))
    yield from finished()
