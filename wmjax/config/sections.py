"""The config's sections, one frozen dataclass per stage or concern (env, data, V, M, C, the
rehearsal generator, the schedule, analysis, figures, precision, processes); each validates
its own fields in `__post_init__` with a one-line ConfigError naming the field."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from wmjax.config.checks import _check, _check_positive_ints


@dataclass(frozen=True)
class EnvConfig:
    """Atari through gymnasium + ale-py (design §1)."""

    frameskip: int = 4
    """Emulator frames per agent step."""
    repeat_action_probability: float = 0.0
    """Sticky-action probability; 0 makes the games non-stochastic (design §1)."""
    obs_size: int = 64
    """Side of the square RGB observation, stored as uint8."""
    n_actions: int = 6
    """Actions 0..5 of the full action set: NOOP, FIRE, UP, RIGHT, LEFT, DOWN."""

    def __post_init__(self) -> None:
        _check_positive_ints(self, "env", ("frameskip",))
        _check(
            0.0 <= self.repeat_action_probability <= 1.0,
            "env.repeat_action_probability",
            "a probability in [0, 1]",
            self.repeat_action_probability,
        )
        _check(self.obs_size == 64, "env.obs_size", "64 (the VAE's input size)", self.obs_size)
        _check(self.n_actions == 6, "env.n_actions", "6 (design §1)", self.n_actions)


@dataclass(frozen=True)
class DataConfig:
    """The random-policy rollout dataset (design §1)."""

    rollouts_per_game: int = 1000
    """Rollouts collected per game (N)."""
    min_len: int = 100
    """Rollouts shorter than this many steps are dropped and replaced."""
    max_len: int = 1000
    """Tmax: rollouts are truncated at this many steps (last done 0)."""
    train_fraction: float = 0.9
    """The first fraction of each game's rollouts is `train`, the rest `test`."""
    repeat_prob: float = 0.5
    """Random data policy: probability of repeating the previous action."""
    n_envs: int = 8
    """Emulators stepped in parallel by the collector."""
    rollouts_per_shard: int = 50
    """Rollouts per on-disk shard (the unit of atomic writes and of resume)."""
    seed: int = 0
    """Seed of the collected games: every master seed reuses the same dataset, as the paper
    collects its data once."""

    def __post_init__(self) -> None:
        _check(self.seed >= 0, "data.seed", "an integer >= 0", self.seed)
        _check(
            self.rollouts_per_game >= 2,
            "data.rollouts_per_game",
            "an integer >= 2",
            self.rollouts_per_game,
        )
        _check(self.min_len >= 2, "data.min_len", "an integer >= 2", self.min_len)
        _check(
            self.max_len >= self.min_len,
            "data.max_len",
            f"an integer >= data.min_len ({self.min_len})",
            self.max_len,
        )
        _check(
            0.0 < self.train_fraction < 1.0,
            "data.train_fraction",
            "a number in (0, 1)",
            self.train_fraction,
        )
        _check(
            1 <= self.n_train < self.rollouts_per_game,
            "data.train_fraction",
            "a split leaving >= 1 train and >= 1 test rollout",
            self.train_fraction,
        )
        _check(
            0.0 <= self.repeat_prob <= 1.0,
            "data.repeat_prob",
            "a probability in [0, 1]",
            self.repeat_prob,
        )
        _check_positive_ints(self, "data", ("n_envs", "rollouts_per_shard"))

    @property
    def n_train(self) -> int:
        """Number of training rollouts per game (the rest are test rollouts)."""
        return int(self.rollouts_per_game * self.train_fraction + 1e-9)


@dataclass(frozen=True)
class VAEConfig:
    """V: the convolutional VAE and its training (design §2)."""

    latent_dim: int = 32
    """L: size of the latent z."""
    batch_size: int = 32
    """Frames per V training batch."""
    learning_rate: float = 1e-4
    """Adam learning rate (choice)."""
    epoch_samples: int = 100_000
    """Samples per V epoch."""
    patience: int = 30
    """Stop after this many epochs in a row without a test-loss decrease > min_delta."""
    min_delta: float = 1e-4
    """Smallest test-loss decrease that counts as progress."""
    max_epochs: int = 1000
    """Hard cap on V epochs."""
    kl_tolerance: bool = True
    """Ha's KL tolerance: floor the KL at kl_tolerance_per_dim * latent_dim (choice)."""
    kl_tolerance_per_dim: float = 0.5
    """KL floor per latent dim when kl_tolerance is on."""
    formulation: Literal["fast", "plain"] = "fast"
    """Conv formulation: `fast` (space-to-depth / phase convs, same parameters) or `plain` flax."""
    patch_products: bool | Literal["auto"] = "auto"
    """The fast formulation's stride-1 convs as patch matrix products in training too (false:
    XLA's convolutions there; forward-only encoding uses the products either way). "auto":
    the form measured faster on this CPU (`wmjax.infra.hardware.resolve_patch_products`:
    XLA's convolutions on AMD's family 19h, the products elsewhere; docs/timings.md), and a
    resumed run keeps the form it started with. The choice changes V's rounding only."""
    test_samples: int = 10_000
    """Test frames scored after every V epoch (a fixed subset)."""
    encode_batch: int = 256
    """Frames per batch when encoding the dataset to mu, logvar (V forward only: the latents do
    not depend on it; the cpu preset's 32 encoded 3× faster than 256 on the AMD CPU,
    docs/timings.md)."""
    test_batch: int = 256
    """Frames per batch when scoring V's test frames after each epoch (each batch draws its
    own ε: part of the test loss's definition)."""

    def __post_init__(self) -> None:
        _check_positive_ints(self, "vae", ("latent_dim", "batch_size"))
        _check(self.learning_rate > 0, "vae.learning_rate", "a number > 0", self.learning_rate)
        _check(
            self.epoch_samples >= self.batch_size,
            "vae.epoch_samples",
            f"an integer >= vae.batch_size ({self.batch_size})",
            self.epoch_samples,
        )
        _check_positive_ints(self, "vae", ("patience",))
        _check(self.min_delta >= 0, "vae.min_delta", "a number >= 0", self.min_delta)
        _check_positive_ints(self, "vae", ("max_epochs",))
        _check(
            self.kl_tolerance_per_dim >= 0,
            "vae.kl_tolerance_per_dim",
            "a number >= 0",
            self.kl_tolerance_per_dim,
        )
        _check(
            self.formulation in ("fast", "plain"),
            "vae.formulation",
            "'fast' or 'plain'",
            self.formulation,
        )
        _check(
            isinstance(self.patch_products, bool) or self.patch_products == "auto",
            "vae.patch_products",
            "true, false or 'auto'",
            self.patch_products,
        )
        _check_positive_ints(self, "vae", ("test_samples", "encode_batch", "test_batch"))


@dataclass(frozen=True)
class MDNConfig:
    """M: the LSTM mixture-density network and its training (design §3)."""

    hidden_size: int = 256
    """H: LSTM units (choice)."""
    n_mixtures: int = 5
    """G: Gaussian mixtures per latent dim (choice)."""
    seq_len: int = 32
    """Steps per training segment (h = 0 at its start); a batch holds
    `rehearsal.real_per_batch` real segments (and `rehearsal.sim_per_batch` simulated ones)."""
    batches_per_epoch: int = 100
    """M training batches per epoch."""
    learning_rate: float = 1e-3
    """Adam learning rate (choice)."""
    grad_clip: float = 1.0
    """Global-norm gradient clip (choice)."""
    eval_segments: int = 1024
    """Fixed test segments per task scored after every epoch (up to this many) (choice)."""
    eval_seed: int = 1234
    """Seed of the fixed test segments and of their one fixed z draw (choice)."""
    divergence_loss: float = 1e6
    """M has diverged when a train or test loss exceeds this in absolute value (or is not
    finite) (choice): a loss per output unit near 1 at init never legitimately gets there."""

    def __post_init__(self) -> None:
        _check_positive_ints(self, "mdn", ("hidden_size", "n_mixtures"))
        _check(self.seq_len >= 2, "mdn.seq_len", "an integer >= 2", self.seq_len)
        _check_positive_ints(self, "mdn", ("batches_per_epoch",))
        _check(self.learning_rate > 0, "mdn.learning_rate", "a number > 0", self.learning_rate)
        _check(self.grad_clip > 0, "mdn.grad_clip", "a number > 0", self.grad_clip)
        _check_positive_ints(self, "mdn", ("eval_segments",))
        _check(
            self.divergence_loss > 0, "mdn.divergence_loss", "a number > 0", self.divergence_loss
        )


ACTING = ("host", "xla")


@dataclass(frozen=True)
class A2CConfig:
    """C: the A2C controller on [z, h] and its distillation from C* (design §4)."""

    enabled: bool = True
    """Train C after M in every exposure; off gives the M-only experiment."""
    hidden_size: int = 512
    """Units of C's one hidden layer."""
    n_envs: int = 16
    """Parallel environments (choice)."""
    n_steps: int = 5
    """Steps per A2C rollout (choice)."""
    gamma: float = 0.99
    """Discount (choice)."""
    entropy_weight: float = 0.01
    """Entropy bonus weight (choice)."""
    value_weight: float = 0.5
    """Value-loss weight (choice)."""
    learning_rate: float = 1e-4
    """RMSprop learning rate (choice)."""
    rms_decay: float = 0.99
    """RMSprop alpha (choice)."""
    rms_eps: float = 1e-5
    """RMSprop epsilon (choice)."""
    grad_clip: float = 5.0
    """Global-norm gradient clip (choice)."""
    frames_per_exposure: int = 1_000_000
    """Real frames (agent steps) of the current task per exposure."""
    distill_every: int = 30_000
    """Real frames between distillation phases when rehearsing."""
    distill_frames: int = 30_000
    """Simulated frames trained with the distillation loss per phase."""
    distill_tau: float = 0.01
    """Softmax temperature of the distillation loss."""
    reward_window: int = 30_000
    """Frames per window of the median-episode-reward metric."""
    max_episode_steps: int = 27_000
    """Episode cap of C's envs in agent steps (choice): ALE v5's 108,000 emulator frames at
    frameskip 4 (design §1's Tmax = 1000 is for the stored data rollouts). A capped episode counts
    as ended (its score enters the reward metric; no bootstrap past it)."""
    distill_batch_rollouts: int = 16
    """Simulated rollouts per distillation minibatch (choice) (16 x 32 steps = 512 frames)."""
    head_init_scale: float = 1e-3
    """Scale of C's actor and critic kernels at init (choice) (DeepRL's layer_init(..., 1e-3))."""
    env_groups: int = 1
    """Groups the n_envs envs are stepped in (choice): with 2, one group's emulators step in
    their threads while C acts on the other (double-buffered acting). 1: all envs in lockstep.
    The A2C update is the same either way (`wmjax.controller.loop`). Host acting only."""
    acting: str = "host"
    """Where C's envs are stepped (choice): "host" (from Python, one jitted act per step) or
    "xla" (a whole rollout and its update in one jitted program, the env step an XLA call into
    ale-py's C++ vector env)."""

    def __post_init__(self) -> None:
        for name in (
            "max_episode_steps",
            "distill_batch_rollouts",
            "hidden_size",
            "n_envs",
            "n_steps",
            "frames_per_exposure",
            "distill_every",
            "distill_frames",
            "reward_window",
            "env_groups",
        ):
            value = getattr(self, name)
            _check(value >= 1, f"a2c.{name}", "an integer >= 1", value)
        _check(self.acting in ACTING, "a2c.acting", " | ".join(ACTING), self.acting)
        _check(
            self.acting == "host" or self.env_groups == 1,
            "a2c.env_groups",
            "1 with a2c.acting=xla (env groups are a way of host acting)",
            self.env_groups,
        )
        _check(
            self.env_groups <= self.n_envs,
            "a2c.env_groups",
            f"an integer in 1..a2c.n_envs ({self.n_envs})",
            self.env_groups,
        )
        _check(0.0 <= self.gamma <= 1.0, "a2c.gamma", "a number in [0, 1]", self.gamma)
        for name in ("entropy_weight", "value_weight"):
            value = getattr(self, name)
            _check(value >= 0, f"a2c.{name}", "a number >= 0", value)
        for name in ("learning_rate", "rms_eps", "grad_clip", "distill_tau", "head_init_scale"):
            value = getattr(self, name)
            _check(value > 0, f"a2c.{name}", "a number > 0", value)
        _check(0.0 < self.rms_decay < 1.0, "a2c.rms_decay", "a number in (0, 1)", self.rms_decay)


@dataclass(frozen=True)
class RehearsalConfig:
    """Pseudo-rehearsal from the frozen M*/C* (design §5)."""

    n_rollouts: int = 1000
    """Simulated rollouts generated at the start of each exposure."""
    length: int = 32
    """Steps per simulated rollout (choice)."""
    temperature: float = 1.0
    """Sampling temperature of M*'s mixture (choice)."""
    real_per_batch: int = 16
    """Real segments per rehearsal batch (choice)."""
    sim_per_batch: int = 16
    """Simulated rollouts per rehearsal batch (choice)."""
    generation: Literal["stored", "on_demand"] = "stored"
    """`stored`: n_rollouts generated once per exposure and kept; `on_demand`: afresh every epoch."""
    data_mode: Literal["random", "agent"] = "random"
    """Real M data: the stored random rollouts, or new ones collected by M*/C* acting (choice)."""
    agent_rollouts: int = 900
    """With data_mode 'agent': rollouts M*/C* collect for each exposure after the first (the
    stored training rollouts per game at paper scale)."""

    def __post_init__(self) -> None:
        _check_positive_ints(self, "rehearsal", ("n_rollouts",))
        _check(self.length >= 2, "rehearsal.length", "an integer >= 2", self.length)
        _check(self.temperature > 0, "rehearsal.temperature", "a number > 0", self.temperature)
        _check_positive_ints(self, "rehearsal", ("real_per_batch", "sim_per_batch"))
        _check(
            self.generation in ("stored", "on_demand"),
            "rehearsal.generation",
            "'stored' or 'on_demand'",
            self.generation,
        )
        _check(
            self.data_mode in ("random", "agent"),
            "rehearsal.data_mode",
            "'random' or 'agent'",
            self.data_mode,
        )
        _check_positive_ints(self, "rehearsal", ("agent_rollouts",))


@dataclass(frozen=True)
class ScheduleConfig:
    """The task-exposure schedule (design §6)."""

    epochs_per_task: int = 30
    """M epochs per task over all its exposures."""
    exposures_per_task: int = 3
    """Exposures each task's epochs are split into."""
    min_epochs: int = 3
    """Shortest exposure, in epochs."""
    order: Literal["shuffled", "given"] = "shuffled"
    """`shuffled`: exposures in a random order per replication (first fixed, design §6); `given`:
    the tasks in config order, that sequence repeated once per exposure (Supplement 1)."""
    early_stopping: int = 0
    """Patience of early stopping within an exposure (design §8): the exposure ends once the
    current task's test loss has not decreased for this many epochs in a row; 0 = off. The
    exposure's remaining epochs then train nothing and record the stopped model's test loss,
    so every curve keeps one value per scheduled epoch."""

    def __post_init__(self) -> None:
        _check(
            self.order in ("shuffled", "given"),
            "schedule.order",
            "'shuffled' or 'given'",
            self.order,
        )
        _check(
            self.early_stopping >= 0,
            "schedule.early_stopping",
            "an integer >= 0 (0 = off)",
            self.early_stopping,
        )
        _check_positive_ints(
            self, "schedule", ("epochs_per_task", "exposures_per_task", "min_epochs")
        )
        _check(
            self.exposures_per_task * self.min_epochs <= self.epochs_per_task,
            "schedule.min_epochs",
            f"exposures_per_task * min_epochs <= epochs_per_task ({self.exposures_per_task} * {self.min_epochs} > {self.epochs_per_task})",
            self.min_epochs,
        )


@dataclass(frozen=True)
class AnalysisConfig:
    """Supplement 1's labelling of pseudo-samples (design §8)."""

    samples_per_task: int = 10_000
    """V latents (μ) of test frames per task that the KNN classifier and the UMAP are fitted on."""
    pseudo_samples: int = 10_000
    """Simulated z's labelled per iteration (drawn from the iteration's rehearsal rollouts)."""
    knn_neighbors: int = 5
    """k of the KNN classifier (choice)."""
    umap_neighbors: int = 15
    """UMAP n_neighbors (choice) (umap-learn's default)."""
    umap_min_dist: float = 0.1
    """UMAP min_dist (choice) (umap-learn's default)."""
    umap_points: int = 2_000
    """Pseudo-samples per iteration drawn in the UMAP figure (all of them are labelled)."""
    exposure_params: Literal["first", "every"] = "first"
    """Whose M (and C) parameters after each exposure the run keeps: replication 0's (`first`,
    what the figures read) or every replication's (`every`: supplement 1 labels each
    replication's pseudo-samples)."""

    def __post_init__(self) -> None:
        _check(
            self.exposure_params in ("first", "every"),
            "analysis.exposure_params",
            "'first' or 'every'",
            self.exposure_params,
        )
        for name in ("samples_per_task", "pseudo_samples", "knn_neighbors", "umap_points"):
            value = getattr(self, name)
            _check(value >= 1, f"analysis.{name}", "an integer >= 1", value)
        _check(
            self.umap_neighbors >= 2,
            "analysis.umap_neighbors",
            "an integer >= 2",
            self.umap_neighbors,
        )
        _check(
            0.0 <= self.umap_min_dist <= 1.0,
            "analysis.umap_min_dist",
            "a number in [0, 1]",
            self.umap_min_dist,
        )


@dataclass(frozen=True)
class FiguresConfig:
    """How figures are written (presentation only: changing it never changes a number)."""

    format: Literal["png", "pdf"] = "png"
    """File format of every figure: `png` (raster, 200 dpi) or `pdf` (vector, for a paper)."""

    enabled: bool = True
    """Draw the figures (`--figures.no-enabled`: metrics, scorecard and report only, e.g. for
    the slices of a run that `wmjax.merge` joins and draws; the same command with the figures
    on draws them afterwards from the finished run)."""

    def __post_init__(self) -> None:
        _check(self.format in ("png", "pdf"), "figures.format", "'png' or 'pdf'", self.format)
        _check(isinstance(self.enabled, bool), "figures.enabled", "true or false", self.enabled)


@dataclass(frozen=True)
class PrecisionConfig:
    """The dtype V, M and C compute their matmuls and convolutions in (`wmjax.models.precision`)."""

    compute_dtype: str = "float32"
    """auto | float32 | bfloat16: the inputs of every matmul and convolution of V, M, C and the
    rehearsal generator; they accumulate in float32, and parameters, optimizer states, losses
    and the MDN's log-density stay float32. `auto` is bfloat16 where the device computes it
    natively (a GPU; a CPU with AMX-BF16 or AVX512-BF16), float32 elsewhere
    (`wmjax.infra.hardware`); a run records the dtype it resolved to and resumes with it."""

    def __post_init__(self) -> None:
        allowed = ("auto", "float32", "bfloat16")
        _check(
            self.compute_dtype in allowed,
            "precision.compute_dtype",
            " | ".join(allowed),
            self.compute_dtype,
        )


@dataclass(frozen=True)
class DistributedConfig:
    """The run's processes (`wmjax.infra.distributed`); unset, JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES and JAX_PROCESS_ID are read, else the run is one process."""

    coordinator: str = ""
    """host:port of process 0's coordination service (every process passes the same)."""
    num_processes: int = 1
    process_id: int = 0

    def __post_init__(self) -> None:
        n = self.num_processes
        _check(n >= 1, "distributed.num_processes", "an integer >= 1", n)
        _check(0 <= self.process_id < n, "distributed.process_id", f"0..{n - 1}", self.process_id)
