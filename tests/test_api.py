"""The Python API (wmjax.api): a finished smoke run read back in a fresh interpreter, the plots
as matplotlib Figures (PDF on request, no backend switched), and the figures stage in PDF."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from wmjax import api
from wmjax.analysis import figures, plots
from wmjax.analysis.report import write_report
from wmjax.config import ConfigError, ExperimentConfig, upgrade_recorded


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    """`code` in a fresh interpreter, with `env` added to the environment (output captured)."""
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=dict(os.environ, **env),
        capture_output=True,
        text=True,
        timeout=300,
    )


LOAD_RUN = """
    import json, sys
    import wmjax
    run = wmjax.load_run(sys.argv[1])
    light = "jax" not in sys.modules  # config and metrics only: JAX starts on first use
    import jax, numpy as np
    shapes = lambda tree: jax.tree.map(lambda x: list(x.shape), tree)
    total = lambda tree: float(sum(np.abs(np.asarray(x)).sum() for x in jax.tree.leaves(tree)))
    print(json.dumps({
        "light": light,
        "config": run.config.to_dict(),
        "metrics_keys": sorted(run.metrics),
        "schedule": [e.task for e in run.schedule],
        "vae": shapes(run.vae_params),
        "m": {c: [shapes(p) for p in ps] for c, ps in run.m_params.items()},
        "m_totals": [total(p) for p in run.m_params["with_rehearsal"]],
        "c": {c: [shapes(p) for p in ps] for c, ps in run.c_params.items()},
    }))
"""


def test_load_run_in_a_fresh_interpreter(smoke_run):
    """`import wmjax; wmjax.load_run(path)` alone (no JAX until a parameter is asked for):
    the config equals config.json, the metrics are metrics.json's, V's parameters and M's and
    C's after each exposure of both conditions are restored with the config's shapes."""
    out = smoke_run / "run"
    result = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(LOAD_RUN), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    loaded = json.loads(result.stdout.splitlines()[-1])
    assert loaded["light"]
    assert loaded["config"] == json.loads((out / "config.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    assert loaded["metrics_keys"] == sorted(metrics)
    config = api.load_run(out).config
    schedule = [e["task"] for e in metrics["replications"][0]["schedule"]]
    assert loaded["schedule"] == schedule
    latent, hidden = config.vae.latent_dim, config.mdn.hidden_size
    assert loaded["vae"]["params"]["encoder_mu"]["kernel"][-1] == latent
    for name in ("m", "c"):
        assert set(loaded[name]) == {"with_rehearsal", "without_rehearsal"}
        for trees in loaded[name].values():
            assert len(trees) == len(schedule) and all(t == trees[0] for t in trees)
    lstm = loaded["m"]["with_rehearsal"][0]["params"]["lstm"]
    assert lstm["input_kernel"] == [latent, 4 * hidden]
    assert lstm["recurrent_kernel"] == [hidden, 4 * hidden]
    actor = loaded["c"]["with_rehearsal"][0]["params"]["actor"]
    assert actor["kernel"] == [config.a2c.hidden_size, config.env.n_actions]
    assert len(set(loaded["m_totals"])) == len(schedule)  # each exposure its own parameters


def test_load_run_errors_are_one_line(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such run directory"):
        api.load_run(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="not a run directory: it has no config.json"):
        api.load_run(tmp_path)
    (tmp_path / "config.json").write_text('{"seed": 0, "colour": "blue"}')
    with pytest.raises(ConfigError, match="colour is not a field") as error:
        api.load_run(tmp_path)
    assert "\n" not in str(error.value)


def test_from_dict_defaults_sections_a_run_predates():
    recorded = json.loads(json.dumps(ExperimentConfig(seed=3).to_dict()))
    for newer in ("figures", "progress", "track"):
        recorded.pop(newer)
    recorded["data"].pop("seed", None)
    recorded["a2c"].pop("env_groups")
    recorded["vae"].pop("patch_products")
    config = ExperimentConfig.from_dict(upgrade_recorded(recorded))
    assert config.a2c.env_groups == 1  # stepped its envs in lockstep
    assert config.vae.patch_products is False  # trained V with XLA's convolutions
    assert ExperimentConfig().vae.patch_products == "auto"  # the CPU's faster form, resolved
    assert config.figures.format == "png" and config.progress and not config.track
    assert config.tasks == ExperimentConfig().tasks and isinstance(config.tasks, tuple)
    assert config.data.seed == 3  # collected with the master seed before data.seed existed


def test_a_plot_returns_a_figure_and_saves_a_pdf(tmp_path):
    from matplotlib.figure import Figure

    summary = {
        t: {
            "with_rehearsal": {"mean": 0.4, "sem": 0.01},
            "without_rehearsal": {"mean": 0.6, "sem": 0.01},
            "paired_diff": {"mean": -0.2, "ci95": [-0.3, -0.1]},
        }
        for t in ("riverraid", "tutankham")
    }
    shown = plots.percent_bars(summary, ["riverraid", "tutankham"])  # no path: nothing written
    assert isinstance(shown, Figure) and not list(tmp_path.iterdir())
    path = tmp_path / "bars.pdf"
    assert isinstance(plots.percent_bars(summary, ["riverraid", "tutankham"], path), Figure)
    assert path.read_bytes()[:4] == b"%PDF"
    assert [p.name for p in tmp_path.iterdir()] == ["bars.pdf"]  # the temporary file renamed
    # the same figure saves the same bytes (no creation date in the PDF)
    plots.save_figure(shown, tmp_path / "again.pdf")
    assert (tmp_path / "again.pdf").read_bytes() == path.read_bytes()


def test_importing_the_plots_keeps_the_backend():
    """A notebook's backend (here a non-default one, set through MPLBACKEND) survives
    importing and using wmjax's plots, and nothing is left registered with pyplot."""
    result = _python(
        """
        import matplotlib
        import matplotlib.pyplot as plt
        before = matplotlib.get_backend()
        import wmjax.analysis.plots, wmjax.analysis.plots_supp
        diff = {"riverraid": {"paired_diff": {"mean": -0.1, "ci95": [-0.2, 0.0]}}}
        wmjax.analysis.plots.decomposition_plot({"total": diff}, ["riverraid"])
        print(before, matplotlib.get_backend(), len(plt.get_fignums()))
        """,
        MPLBACKEND="svg",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.split() == ["svg", "svg", "0"]


def test_a_run_starts_without_the_plotting_and_statistics_libraries():
    """Loading every experiment (what `python -m wmjax.run` does before its first stage) imports
    neither matplotlib, scipy nor tensorboardX: each is imported where it is first used (a
    figure, a CI, an event file), so a CLI error or a resumed stage does not wait for them."""
    result = _python(
        """
        import sys
        from wmjax.pipeline.experiments import load_experiment
        for name in ("main", "methods", "supp1", "supp2"):
            load_experiment(name)
        print(sorted(m for m in ("matplotlib", "scipy", "tensorboardX") if m in sys.modules))
        """
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.split() == ["[]"]


def test_figures_in_pdf_from_the_run_directory(smoke_run, tmp_path):
    """The run's summary figures with figures.format pdf, from a copy of the finished run:
    every figure a .pdf, linked as such by the report."""
    out = tmp_path / "run"
    shutil.copytree(smoke_run / "run", out, ignore=shutil.ignore_patterns("checkpoints"))
    shutil.rmtree(out / "figures")
    run = api.load_run(out)
    config = dataclasses.replace(
        run.config, figures=dataclasses.replace(run.config.figures, format="pdf")
    )
    made = figures.summary_figures(config, out, run.metrics)
    assert made and all(path.endswith(".pdf") for _, path in made)
    assert sorted(p.name for p in (out / "figures").iterdir()) == sorted(
        os.path.basename(p) for _, p in made
    )
    for _, path in made:
        assert (out / path).read_bytes()[:4] == b"%PDF"
    report = write_report(out, run.config.to_dict(), run.metrics, made).read_text()
    assert "](figures/percent_loss.pdf)" in report and ".png" not in report


def test_stages_resume_a_finished_run(smoke_run, tmp_path):
    """The stage wrappers on a copy of the finished run skip what it holds: `train_v` returns
    V's best parameters at once (those `load_run` restores), `encode` finds every latent."""
    import jax

    out = tmp_path / "run"
    shutil.copytree(smoke_run / "run", out, ignore=shutil.ignore_patterns("checkpoints"))
    run = api.load_run(out)
    config = dataclasses.replace(run.config, out=str(out))
    lines: list[str] = []
    params = api.train_v(config, log=lines.append, progress=False)
    same = jax.tree.map(lambda a, b: bool((a == b).all()), params, run.vae_params)
    assert all(jax.tree.leaves(same))
    written = {p.name: p.stat().st_mtime_ns for p in (out / "latents").iterdir()}
    api.encode(config, params, log=lines.append, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "latents").iterdir()} == written
    assert any(line.startswith("[V] best test loss") for line in lines)
