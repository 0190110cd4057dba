"""The stages of the main experiment, in order: collect, V, encode, the continual M loop,
metrics, figures, report. Each stage skips what the run directory (or the dataset) already
holds, so the same command resumes a killed run. `run_main` runs them all.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.checkpoint import restore_checkpoint
from wmjax.config import ConfigError, ExperimentConfig
from wmjax.data import FrameIndex, collect, is_complete, load_split
from wmjax.latents import Latents, from_rollouts, has_latents, load_latents, save_latents

Log = Callable[[str], None]


def write_json_atomic(path: Path, payload: Any) -> None:
    """Write `payload` as JSON through a temporary file: a kill leaves the old file or the new."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as handle:
        json.dump(payload, handle, indent=2, sort_keys=True, default=float)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


LOCATION_FIELDS = ("out", "data_dir")
"""Where a run lives may change (a moved folder); everything else must match to resume."""


def prepare_run_dir(config: ExperimentConfig) -> Path:
    """Create the run directory with its resolved config, or check that an existing one was
    made with the same config (resuming under another config is refused)."""
    out = Path(config.out).absolute()
    path = out / "config.json"
    wanted = json.loads(json.dumps(config.to_dict()))
    if path.exists():
        recorded = json.loads(path.read_text())
        changed = [f for f in _changed_fields(recorded, wanted) if f not in LOCATION_FIELDS]
        if changed:
            raise ConfigError(
                f"out={str(out)!r} holds a run with another config (changed: {', '.join(changed)}); "
                "resume with the same options, or choose another --out"
            )
        return out
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, wanted)
    return out


def _changed_fields(a: dict, b: dict, prefix: str = "") -> list[str]:
    changed = []
    for key in sorted(set(a) | set(b)):
        if isinstance(a.get(key), dict) and isinstance(b.get(key), dict):
            changed += _changed_fields(a[key], b[key], f"{prefix}{key}.")
        elif a.get(key) != b.get(key):
            changed.append(prefix + key)
    return changed


# ---- stages -------------------------------------------------------------------------------------


def collect_stage(config: ExperimentConfig, log: Log = print) -> None:
    """Collect every game V and M need, skipping games whose dataset is complete."""
    data = config.data
    for game in dict.fromkeys(config.vae_games + config.tasks):
        expected = dict(
            n_rollouts=data.rollouts_per_game,
            seed=config.seed,
            min_len=data.min_len,
            max_len=data.max_len,
        )
        if is_complete(config.data_dir, game, **expected):
            log(f"[collect] {game}: complete in {config.data_dir}, skipped")
            continue
        collect(
            game,
            data.rollouts_per_game,
            config.data_dir,
            seed=config.seed,
            min_len=data.min_len,
            max_len=data.max_len,
            repeat_prob=data.repeat_prob,
            rollouts_per_shard=data.rollouts_per_shard,
            train_fraction=data.train_fraction,
            n_envs=data.n_envs,
            env_config=config.env,
        )


def vae_stage(
    config: ExperimentConfig, out: Path, log: Log = print, *, progress: bool = True
) -> Any:
    """Train V on every V game's training frames, fully interleaved (resumes; returns at once
    when already trained). Returns V's best parameters."""
    from wmjax.train_vae import train_vae

    train_index = FrameIndex([load_split(config.data_dir, g, "train") for g in config.vae_games])
    test_index = FrameIndex([load_split(config.data_dir, g, "test") for g in config.vae_games])
    rng = np.random.default_rng([config.seed, 2])
    n_test = min(test_index.n_frames, config.vae.test_samples)
    test_frames = test_index.get(np.sort(rng.choice(test_index.n_frames, n_test, replace=False)))
    log(
        f"[V] {train_index.n_frames:,} training frames of {len(config.vae_games)} games, {n_test:,} test frames"
    )
    result = train_vae(
        config.vae, train_index, out, test_frames=test_frames, seed=config.seed, progress=progress
    )
    log(
        f"[V] best test loss {result.best_test_loss:.2f} at epoch {result.best_epoch} of {result.epochs}"
    )
    return result.params


def encode_stage(
    config: ExperimentConfig,
    out: Path,
    vae_params: Any,
    games,
    log: Log = print,
    *,
    progress: bool = True,
) -> None:
    """Encode every rollout of `games` (train and test) to μ, log σ² (float16) under
    `out/latents/`, once."""
    from tqdm.auto import tqdm

    from wmjax.train_vae import encode_dataset, make_vae, make_vae_encoder

    model = make_vae(config.vae)
    encoder = make_vae_encoder(model)
    directory = out / "latents"
    for game in games:
        for split in ("train", "test"):
            if has_latents(directory, game, split):
                continue
            rollouts = load_split(config.data_dir, game, split)
            frames = (
                r.frames
                for r in tqdm(
                    rollouts,
                    desc=f"encode {game} {split}",
                    unit="rollout",
                    disable=not progress,
                    leave=False,
                )
            )
            encoded = list(
                encode_dataset(
                    vae_params,
                    frames,
                    model=model,
                    batch_size=config.vae.encode_batch,
                    encoder=encoder,
                )
            )
            save_latents(directory, game, split, from_rollouts(rollouts, encoded))
        log(f"[encode] {game}: latents in {directory}")


def load_task_latents(out: Path, tasks, split: str) -> dict[str, Latents]:
    return {task: load_latents(out / "latents", task, split) for task in tasks}


# ---- figures -------------------------------------------------------------------------------------


def _mixture_mean(outputs) -> jax.Array:
    """E[z_{t+1}] under the MDN: sum_g softmax(Π)_g μ_g, per latent dim."""
    return jnp.sum(jax.nn.softmax(outputs.pi_logits, axis=-1) * outputs.mu, axis=-1)


def figures_stage(
    config: ExperimentConfig, out: Path, metrics: dict, vae_params: Any, runner, log: Log = print
) -> list[tuple[str, str]]:
    """Every figure of SPEC §7 for the M experiment; returns (caption, relative path) pairs."""
    from wmjax import plots
    from wmjax.models.vae import VAE
    from wmjax.rehearsal import make_rollout_decoder, rollout_gif_name, write_rollout_gif
    from wmjax.train_vae import make_vae

    figures_dir = out / "figures"
    tasks = list(config.tasks)
    made: list[tuple[str, str]] = []

    def add(caption: str, path: Path) -> None:
        made.append((caption, str(path.relative_to(out))))

    for r, replication in enumerate(metrics["replications"]):
        add(
            f"Test loss of M per task, replication {r} (solid: with rehearsal, dashed: without; grey: the task trains)",
            plots.loss_curves(replication, tasks, figures_dir / f"loss_curves_rep{r}.png"),
        )
    add(
        "Percent of total integrated test loss (mean ± SEM) and the paired difference with its 95% CI",
        plots.percent_bars(
            metrics["summary"]["percent_loss"], tasks, figures_dir / "percent_loss.png"
        ),
    )
    windows = {"total": metrics["summary"]["percent_loss"], **metrics["summary"]["decompositions"]}
    add(
        "Supplement-2 decompositions: paired differences of percent loss per window",
        plots.decomposition_plot(windows, tasks, figures_dir / "decompositions.png"),
    )
    if "percent_reward" in metrics["summary"]:
        for r, replication in enumerate(metrics["replications"]):
            add(
                f"C's median episode score per {config.a2c.reward_window:,}-frame window, replication {r} (solid: with rehearsal and distillation, dashed: without; grey: the task's exposures)",
                plots.reward_curves(
                    replication,
                    tasks,
                    figures_dir / f"reward_curves_rep{r}.png",
                    frames_per_exposure=config.a2c.frames_per_exposure,
                ),
            )
        add(
            "Percent of total integrated median score of C (mean ± SEM) and the paired difference with its 95% CI",
            plots.percent_bars(
                metrics["summary"]["percent_reward"],
                tasks,
                figures_dir / "percent_reward.png",
                what="reward",
            ),
        )

    # reconstruction grids and GIFs from replication 0's parameters after each exposure
    vae_model = make_vae(config.vae)
    decoder = make_rollout_decoder(lambda p, z: vae_model.apply(p, z, method=VAE.decode))
    template = runner.param_template()
    c_template = runner.controller_template()
    schedule = runner.schedules[0]
    restored = {
        condition: [
            restore_checkpoint(out / "exposure_params" / condition, template, step=e)
            for e in range(len(schedule))
        ]
        for condition in ("with_rehearsal", "without_rehearsal")
    }
    if all(r is not None for rs in restored.values() for r in rs):
        params = {condition: [r[1] for r in rs] for condition, rs in restored.items()}
        steps = min(8, config.mdn.seq_len)
        test = load_task_latents(out, tasks, "test")
        predict = jax.jit(lambda p, z, a: _mixture_mean(runner.model.apply(p, z, a)[0]))
        for task in tasks:
            latents = test[task]
            n = int(latents.lengths[0])
            take = min(steps + 1, n)
            z = latents.mu[:take].astype(np.float32)[None]
            actions = latents.actions[:take][None]
            grids = {}
            for condition in ("without_rehearsal", "with_rehearsal"):
                predicted = np.stack(
                    [np.asarray(predict(p, z, actions))[0, : take - 1] for p in params[condition]]
                )
                grids[condition] = np.asarray(decoder(vae_params, jnp.asarray(predicted)))
            real_frames = np.asarray(load_split(config.data_dir, task, "test")[0].frames[1:take])
            path = plots.reconstruction_grid(
                grids["without_rehearsal"],
                grids["with_rehearsal"],
                real_frames,
                figures_dir / f"reconstruction_{task}.png",
                title=f"{task}: one-step predictions of M after each exposure",
            )
            add(
                f"{task}: M's one-step predictions decoded by V after each exposure (left: without rehearsal, middle: with, right: real)",
                path,
            )
        gif_dir = figures_dir / "gifs"
        for exposure in range(1, len(schedule)):
            c_params = None
            if c_template is not None:  # the GIFs show what M*/C* rehearsed
                c_params = restore_checkpoint(
                    out / "exposure_controller" / "with_rehearsal", c_template, step=exposure - 1
                )[1]
            pool = runner.pseudo_samples(
                params["with_rehearsal"][exposure - 1], 0, exposure, 0, c_params
            )
            frames = np.asarray(decoder(vae_params, pool.z[:16]))
            path = write_rollout_gif(
                gif_dir, exposure + 1, schedule[exposure].task, frames, np.asarray(pool.mask[:16])
            )
            if exposure == 1:
                add(
                    f"Simulated rollouts used for rehearsal (iteration {exposure + 1}, task {schedule[exposure].task}); every iteration is in figures/gifs/ as m.X.Y.gif",
                    path,
                )
        log(
            f"[figures] reconstruction grids and {len(schedule) - 1} GIFs ({rollout_gif_name(2, schedule[1].task)} ...) in {figures_dir}"
        )
    else:
        log("[figures] exposure parameters incomplete: reconstruction grids and GIFs skipped")
    return made


# ---- the whole experiment ----------------------------------------------------------------------


def run_main(config: ExperimentConfig, log: Log = print, *, progress: bool = True) -> dict:
    """Every stage of `config.experiment`: the main experiment (C included unless a2c.enabled
    is off) or a supplement (M only; its analysis and figures from `wmjax.supplementary`).
    Returns the metrics."""
    from wmjax.continual import ContinualRunner
    from wmjax.report import build_metrics, write_report
    from wmjax.supplementary import check_dependencies, supp1_analysis, supp_figures

    check_dependencies(config)
    started = time.perf_counter()
    out = prepare_run_dir(config)
    timings: dict[str, float] = {}

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        start = time.perf_counter()
        value = fn()
        timings[name] = time.perf_counter() - start
        return value

    timed("collect", lambda: collect_stage(config, log))
    vae_params = timed("vae", lambda: vae_stage(config, out, log, progress=progress))
    timed(
        "encode",
        lambda: encode_stage(config, out, vae_params, config.tasks, log, progress=progress),
    )
    train_latents = load_task_latents(out, config.tasks, "train")
    test_latents = load_task_latents(out, config.tasks, "test")
    runner = ContinualRunner(
        config,
        train_latents,
        test_latents,
        out,
        vae_params=vae_params,
        progress=progress,
        log=log,
    )
    replications = timed("continual", runner.run)
    metrics = build_metrics(config.tasks, replications)
    write_json_atomic(out / "metrics.json", metrics)
    if config.experiment == "main":
        figures = timed(
            "figures", lambda: figures_stage(config, out, metrics, vae_params, runner, log)
        )
    else:
        figures = timed("figures", lambda: supp_figures(config, out, metrics))
        if config.experiment == "supp1":
            entry, made = timed(
                "analysis", lambda: supp1_analysis(config, out, runner, metrics, log)
            )
            metrics["supp1"] = entry
            write_json_atomic(out / "metrics.json", metrics)
            figures += made
    timings["total"] = time.perf_counter() - started
    write_json_atomic(out / "timings.json", timings)
    notes = [
        (
            f"C trained for {config.a2c.frames_per_exposure:,} frames per exposure "
            f"({config.a2c.n_envs} envs, episodes capped at {config.a2c.max_episode_steps:,} steps)."
            if config.a2c.enabled
            else "M-only run (a2c.enabled is off): no controller, pseudo-samples act randomly."
        ),
        "Stage times of this invocation (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in timings.items())
        + " (a resumed run only counts what it did).",
    ]
    write_report(out, dataclasses.asdict(config), metrics, figures, notes)
    log(f"[run] done in {timings['total']:.0f} s: {out / 'report.md'}")
    return metrics
