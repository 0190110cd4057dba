"""The figures of design §7 for an experiment with both conditions and every task in each
replication, read from the run directory (metrics, M's and C's parameters after each exposure)
and the loop's programs: loss curves, percent-loss bars, decompositions, reward curves and
bars, reconstruction grids and the GIFs of simulated rollouts. Every figure is written in
`config.figures.format` (png | pdf) under `<run>/figures/` (the GIFs stay GIFs); each function
returns the (caption, path relative to the run directory) of the files it wrote, which the
report links."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.analysis import plots
from wmjax.analysis.report import Figures
from wmjax.analysis.rollout_gifs import make_rollout_decoder, rollout_gif_name, write_rollout_gif
from wmjax.config import ExperimentConfig
from wmjax.continual import LoopPrograms, controller_template, param_template, pseudo_samples
from wmjax.continual.schedule import CONDITIONS, schedules_for
from wmjax.data import load_split
from wmjax.data.latents import load_latents
from wmjax.infra.checkpoint import restore_or_move_aside
from wmjax.infra.progress import Log
from wmjax.models.vae import VAE


def _mixture_mean(outputs) -> jax.Array:
    """E[z_{t+1}] under the MDN: sum_g softmax(Π)_g μ_g, per latent dim."""
    return jnp.sum(jax.nn.softmax(outputs.pi_logits, axis=-1) * outputs.mu, axis=-1)


def _adder(out: Path, made: Figures) -> Callable[[str, Path], None]:
    def add(caption: str, path: Path) -> None:
        made.append((caption, str(path.relative_to(out))))

    return add


def summary_figures(config: ExperimentConfig, out: Path, metrics: dict) -> Figures:
    """Loss curves per replication, percent-loss bars, decompositions, and C's reward curves
    and bars when the run has them."""
    tasks = list(config.tasks)
    made: Figures = []
    save = plots.run_figure_recorder(out, config.figures.format, made)
    first = config.replication_ids.start  # a slice of a run names its own replications
    for r, replication in enumerate(metrics["replications"], start=first):
        save(
            f"Test loss of M per task, replication {r} (solid: with rehearsal, dashed: without; grey: the task trains)",
            f"loss_curves_rep{r}",
            plots.loss_curves(replication, tasks),
        )
    save(
        "Percent of total integrated test loss (mean ± SEM) and the paired difference with its 95% CI",
        "percent_loss",
        plots.percent_bars(metrics["summary"]["percent_loss"], tasks),
    )
    windows = {"total": metrics["summary"]["percent_loss"], **metrics["summary"]["decompositions"]}
    save(
        "Supplement-2 decompositions: paired differences of percent loss per window",
        "decompositions",
        plots.decomposition_plot(windows, tasks),
    )
    if "percent_reward" in metrics["summary"]:
        for r, replication in enumerate(metrics["replications"], start=first):
            save(
                f"C's median episode score per {config.a2c.reward_window:,}-frame window, replication {r} (solid: with rehearsal and distillation, dashed: without; grey: the task's exposures)",
                f"reward_curves_rep{r}",
                plots.reward_curves(
                    replication, tasks, frames_per_exposure=config.a2c.frames_per_exposure
                ),
            )
        save(
            "Percent of total integrated median score of C (mean ± SEM) and the paired difference with its 95% CI",
            "percent_reward",
            plots.percent_bars(metrics["summary"]["percent_reward"], tasks, what="reward"),
        )
    return made


def exposure_params(
    out: Path, programs: LoopPrograms, n_exposures: int, warn: Log = print
) -> dict | None:
    """Replication 0's M parameters after each exposure, per condition (None if one is missing
    or damaged: a damaged one is named in a warning and moved aside)."""
    template = param_template(programs)
    restored = {
        condition: [
            restore_or_move_aside(out / "exposure_params" / condition, template, e, warn=warn)
            for e in range(n_exposures)
        ]
        for condition in CONDITIONS
    }
    if any(r is None for rs in restored.values() for r in rs):
        return None
    return {condition: [r[1] for r in rs] for condition, rs in restored.items()}


def model_figures(
    config: ExperimentConfig,
    out: Path,
    programs: LoopPrograms,
    vae_params: Any,
    log: Log = print,
) -> Figures:
    """Reconstruction grids (M's one-step predictions decoded by V after each exposure) and the
    GIFs of the simulated rollouts M*/C* rehearsed with, from replication 0."""
    made: Figures = []
    schedule = schedules_for(config)[0]
    params = exposure_params(out, programs, len(schedule), log)
    if params is None:
        log("[figures] exposure parameters incomplete: reconstruction grids and GIFs skipped")
        return made
    vae_model = programs.vae_model
    decoder = make_rollout_decoder(lambda p, z: vae_model.apply(p, z, method=VAE.decode))
    decode = partial(decoder, vae_params)  # latents -> V's frames
    save = plots.run_figure_recorder(out, config.figures.format, made)
    _reconstruction_figures(config, out, programs, params, decode, save)
    c_template = controller_template(programs)
    add = _adder(out, made)
    for exposure in range(1, len(schedule)):
        m_params = params[CONDITIONS[0]][exposure - 1]  # M* of the with-rehearsal member
        path = _rollout_gif(out, programs, decode, m_params, c_template, schedule, exposure, log)
        if exposure == 1 and path is not None:
            add(
                f"Simulated rollouts used for rehearsal (iteration {exposure + 1}, task {schedule[exposure].task}); every iteration is in figures/gifs/ as m.X.Y.gif",
                path,
            )
    log(
        f"[figures] reconstruction grids and {len(schedule) - 1} GIFs ({rollout_gif_name(2, schedule[1].task)} ...) in {out / 'figures'}"
    )
    return made


def _reconstruction_figures(
    config: ExperimentConfig,
    out: Path,
    programs: LoopPrograms,
    params: dict,
    decode: Callable,
    save: Callable,
) -> None:
    """Each task's reconstruction grid: M's one-step predictions along the start of a test
    rollout after each exposure, without and with rehearsal, decoded by V beside the real
    frames."""
    steps = min(8, config.mdn.seq_len)
    predict = jax.jit(lambda p, z, a: _mixture_mean(programs.model.apply(p, z, a)[0]))
    for task in config.tasks:
        latents = load_latents(out / "latents", task, "test")
        take = min(steps + 1, int(latents.lengths[0]))
        z = latents.mu[:take].astype(np.float32)[None]
        actions = latents.actions[:take][None]
        without, with_ = (
            _decoded_predictions(predict, decode, params[c], z, actions)
            for c in reversed(CONDITIONS)
        )
        real_frames = np.asarray(load_split(config.data_dir, task, "test")[0].frames[1:take])
        save(
            f"{task}: M's one-step predictions decoded by V after each exposure (left: without rehearsal, middle: with, right: real)",
            f"reconstruction_{task}",
            plots.reconstruction_grid(
                without,
                with_,
                real_frames,
                title=f"{task}: one-step predictions of M after each exposure",
            ),
        )


def _decoded_predictions(
    predict: Callable,
    decode: Callable,
    m_params: list,
    z: np.ndarray,
    actions: np.ndarray,
) -> np.ndarray:
    """The frames V decodes from M's one-step predictions along (z, actions), one row per
    exposure's parameters: (E, T - 1, 64, 64, 3) uint8."""
    steps = z.shape[1] - 1
    predicted = np.stack([np.asarray(predict(p, z, actions))[0, :steps] for p in m_params])
    return np.asarray(decode(jnp.asarray(predicted)))


def _rollout_gif(
    out: Path,
    programs: LoopPrograms,
    decode: Callable,
    m_params: Any,
    c_template: Any,
    schedule: list,
    exposure: int,
    log: Log,
) -> Path | None:
    """The GIF of the simulated rollouts rehearsed on in iteration `exposure` + 1, generated
    again from the saved M* (and C*, where C trains); None, with a warning, where C*'s
    parameters are missing."""
    c_params = None
    if c_template is not None:  # the GIFs show what M*/C* rehearsed
        restored = restore_or_move_aside(
            out / "exposure_controller" / CONDITIONS[0], c_template, exposure - 1, warn=log
        )
        if restored is None:
            log(f"[figures] C*'s parameters of iteration {exposure + 1} missing: GIF skipped")
            return None
        c_params = restored[1]
    pool = pseudo_samples(programs, m_params, 0, exposure, 0, c_params)
    frames = np.asarray(decode(pool.z[:16]))
    return write_rollout_gif(
        out / "figures" / "gifs",
        exposure + 1,
        schedule[exposure].task,
        frames,
        np.asarray(pool.mask[:16]),
    )
