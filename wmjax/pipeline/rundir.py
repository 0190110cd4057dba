"""A run directory's config: create it, check that a resumed run has the same one, grow it to
more replications (only the missing ones train), and the command that grows a run, which
report.md prints beside an open verdict."""

from __future__ import annotations

import copy
import json
import shlex
from pathlib import Path
from typing import Any

from wmjax.config import ConfigError, ExperimentConfig, upgrade_recorded
from wmjax.config.cli import field_type, flag_of
from wmjax.config.experiment import parse_replication_range
from wmjax.infra.io import DamagedFile, write_json_atomic
from wmjax.infra.progress import Log

LOCATION_FIELDS = (
    "out",
    "data_dir",
    "figures.format",
    "figures.enabled",
    "progress",
    "track",
    "devices",
    "distributed.coordinator",
    "distributed.num_processes",
    "distributed.process_id",
)
"""Fields a resumed run may change: where a run lives (a moved folder) and how it presents and
logs its results; everything else must match to resume."""


GROWTH_FIELDS = ("replications", "replication_range")
"""Fields that may change on a run directory to grow it: the replications it holds."""


def prepare_run_dir(config: ExperimentConfig, log: Log = print) -> Path:
    """Create the run directory with its resolved config, or check that an existing one was
    made with the same config (resuming under another config is refused, one line naming the
    fields). A config whose replications include every one the run holds grows it: config.json
    records the new ones and the loop trains only those (`wmjax.continual.placement`); one
    that would drop any is refused."""
    out = Path(config.run_dir).absolute()
    path = out / "config.json"
    wanted = json.loads(json.dumps(config.to_dict()))
    if path.exists():
        recorded = _read_recorded_config(path)
        changed = [f for f in _changed_fields(recorded, wanted) if f not in LOCATION_FIELDS]
        other = [f for f in changed if f not in GROWTH_FIELDS]
        if other:
            raise ConfigError(
                f"out={str(out)!r} holds a run with another config (changed: {', '.join(other)}); "
                "resume with the same options, or choose another --out"
            )
        if changed:
            _check_growth(out, recorded, config)
            held = _held_replications(recorded)
            missing = len(config.replication_ids) - len(held)
            log(
                f"[run] growing {out} from {_describe(held)} to {_describe(config.replication_ids)}: "
                + (
                    f"only the {missing} missing train"
                    if missing
                    else "only the analysis runs again"
                )
            )
            write_json_atomic(path, wanted)
        return out
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, wanted)
    return out


def _held_replications(recorded: dict) -> range:
    """The replications a recorded config.json trains."""
    ids = parse_replication_range(
        recorded.get("replication_range", ""), int(recorded["replications"])
    )
    return ids if ids is not None else range(0)


def _describe(ids: range) -> str:
    return f"{len(ids)} replication{'s' * (len(ids) != 1)} ({ids.start}..{ids.stop - 1})"


def _check_growth(out: Path, recorded: dict, config: ExperimentConfig) -> None:
    """Refuse (one line) a change of the replications that drops any the run holds."""
    held, wanted = _held_replications(recorded), config.replication_ids
    if not set(held) <= set(wanted):
        flag = flag_of("replications")
        raise ConfigError(
            f"replications={config.replications} (replication_range="
            f"{config.replication_ids.start}:{config.replication_ids.stop}) is invalid: out="
            f"{str(out)!r} holds {_describe(held)}; allowed a run that keeps all of them "
            f"({flag} {held.stop} or more: a run grows, never shrinks)"
        )


def _read_recorded_config(path: Path) -> dict:
    """The config a run directory records; `DamagedFile` (one line) where it cannot be read."""
    try:
        return upgrade_recorded(json.loads(path.read_text()))
    except (ValueError, UnicodeDecodeError, TypeError, KeyError, AttributeError) as error:
        raise DamagedFile(
            f"{path} is damaged ({type(error).__name__}): it records the options this run was "
            "made with; restore it, or delete it to resume with the options given now (the "
            "checkpoints are kept)"
        ) from None


def _changed_fields(a: dict, b: dict, prefix: str = "") -> list[str]:
    changed = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict | None) and isinstance(y, dict | None) and (x or y) is not None:
            # a section (or one side lacks it, as in a run recorded before it existed)
            changed += _changed_fields(x or {}, y or {}, f"{prefix}{key}.")
        elif x != y:
            changed.append(prefix + key)
    return changed


def growth_command(config: ExperimentConfig, replications: int) -> str:
    """The command that grows this run to `replications`: `python -m wmjax.run` with the
    experiment, preset, seed and every field that differs from the experiment's preset (the
    compute dtype only where it was set, not resolved from `auto`; of the fields a run may
    change, where it lives alone: not its processes or how it shows progress)."""
    from wmjax.pipeline.experiments import load_experiment

    words = ["python -m wmjax.run"]
    if config.experiment != "main":
        words += ["--experiment", config.experiment]
    words += ["--preset", config.preset, "--seed", str(config.seed)]
    try:
        default = load_experiment(config.experiment).config(config.preset).to_dict()
    except ConfigError:  # the definition moved: every flag but the defaults' is still right
        default = {}
    recorded = json.loads(json.dumps(config.to_dict()))
    skip = {"experiment", "preset", "seed", "replications", "replication_range"}
    skip |= {f for f in LOCATION_FIELDS if f not in ("out", "data_dir", "devices")}
    for field in ("precision.compute_dtype", "vae.patch_products"):
        if _nested(default, field) == "auto":  # the run directory keeps what it resolved to
            skip.add(field)
    for field in _changed_fields(json.loads(json.dumps(default)), recorded):
        if field not in skip:
            words += _flag_words(field, _nested(recorded, field))
    words += ["--replications", str(replications)]
    return " ".join(shlex.quote(w) if i else w for i, w in enumerate(words))


def _nested(tree: dict, field: str) -> Any:
    for name in field.split("."):
        tree = tree.get(name, {}) if isinstance(tree, dict) else {}
    return tree


def _flag_words(field: str, value: Any) -> list[str]:
    """The command-line words that set `field` to `value` (tyro's forms)."""
    flag = flag_of(field)
    if isinstance(value, bool) and field_type(field) is bool:  # tyro's pair of flags
        if value:
            return [flag]
        head, _, name = flag.removeprefix("--").rpartition(".")
        return [f"--{head}.no-{name}" if head else f"--no-{name}"]
    if isinstance(value, list):
        return [flag, *map(str, value)]
    return [flag, str(value)]


def with_growth_commands(metrics: dict, config: ExperimentConfig) -> dict:
    """A copy of `metrics` for report.md in which every scorecard row and methods verdict that
    states the replications it needs (`wmjax.analysis.scorecard.replications_needed`) also
    names the command that grows this run there. metrics.json keeps the counts alone: the
    command names where this run lives, which is no result."""
    metrics = copy.deepcopy(metrics)
    verdicts = metrics.get("field_metrics", {}).get("verdicts", {})
    needs = [row.get("needed") for row in metrics.get("scorecard", [])]
    needs += [v.get("needed") for v in verdicts.values()]
    for need in needs:
        count = (need or {}).get("replications")
        if count is not None and count > len(config.replication_ids):
            need["command"] = growth_command(config, count)
    return metrics
