"""Join run directories that each trained a slice of one experiment's replications
(`--replication-range a:b`, e.g. one machine per task of a job array) into one run directory,
as if one machine had trained them all; `python -m wmjax.merge OUT RUN...` then analyses it.

The runs are one experiment when their configs are equal apart from the slice and where each
lives (`stages.LOCATION_FIELDS`), their code (`provenance.json`: wmjax's sources) and datasets
(every manifest's SHA-256) are the same, and their slices are disjoint and together cover
every replication. Anything else is refused in one line naming what differs.

What the joined directory holds: the config without the slice; V and the latents from the run
that trained replication 0; every run's exposure parameters (`exposure_params/`: replication
0's, and with `analysis.exposure_params=every` each replication's) and group
checkpoints, renumbered after the groups of the runs before it (`checkpoints/group<k>`), with
their records of `log.jsonl` (the same renumbering) and `rewards.jsonl`; `layout.json` listing
every group; each run's TensorBoard events under `tensorboard/merged<i>/`. It is built under
`OUT.tmp` and renamed, so nothing half-written is left at OUT.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from wmjax.config import ConfigError, ExperimentConfig, upgrade_recorded
from wmjax.continual.placement import LAYOUT_FILE
from wmjax.continual.results import EPOCH_LOG, REWARDS_LOG
from wmjax.infra.io import append_jsonl, read_jsonl, write_json_atomic
from wmjax.infra.progress import Log
from wmjax.pipeline import provenance
from wmjax.pipeline.rundir import LOCATION_FIELDS, _changed_fields

FROM_REPLICATION_0 = ("vae", "latents", "provenance.json")
"""What the joined run takes from the run that trained replication 0 (the figures' replication)."""
FROM_EVERY_RUN = ("exposure_params", "exposure_controller")
"""Folders every run adds its replications' files to (they hold disjoint replications)."""


MERGED_FROM = "merged_from.json"
"""The run directories a joined run was made of (absolute paths, sorted)."""


def _merged_from(out: Path) -> list[str] | None:
    try:
        return json.loads((out / MERGED_FROM).read_text())
    except (OSError, ValueError):
        return None


class _Slice:
    """One run directory to join: its config, provenance and layout, read and checked."""

    def __init__(self, path: Path) -> None:
        self.path = path.absolute()
        if not (self.path / "config.json").is_file():
            raise ConfigError(f"{path} is not a run directory (it has no config.json)")
        if not (self.path / "metrics.json").is_file():
            raise ConfigError(
                f"{path} has not finished (no metrics.json): run its command again to finish it, "
                "then merge"
            )
        self.recorded = upgrade_recorded(json.loads((self.path / "config.json").read_text()))
        self.config = ExperimentConfig.from_dict(self.recorded)
        self.provenance = provenance.read(self.path)
        if self.provenance is None:
            raise ConfigError(
                f"{path} records no provenance.json (made before wmjax recorded its code and "
                "datasets): it cannot be shown to be the same experiment"
            )
        self.layout = json.loads((self.path / LAYOUT_FILE).read_text())

    @property
    def ids(self) -> range:
        return self.config.replication_ids


def check_one_experiment(slices: Sequence[_Slice], here: dict | None = None) -> None:
    """ConfigError (one line) unless `slices` are slices of one experiment: the same config
    apart from the slice, the same code and datasets (and, with `here`, the same code as this
    machine's), disjoint slices covering every replication, one layout per device."""
    first = slices[0]
    for other in slices[1:]:
        changed = [
            f
            for f in _changed_fields(first.recorded, other.recorded)
            if f not in LOCATION_FIELDS and f != "replication_range"
        ]
        if changed:
            raise ConfigError(
                f"{other.path} is another experiment than {first.path}: its config differs in "
                f"{', '.join(changed)}"
            )
    references = [(s.path, s.provenance) for s in slices]
    if here is not None:
        references.append((Path("this machine's wmjax"), here))
    for path, recorded in references[1:]:
        code, first_code = recorded["code"], first.provenance["code"]
        if code["source_sha256"] != first_code["source_sha256"]:
            raise ConfigError(
                f"{path} was made by other code than {first.path} (wmjax {code['wmjax']} "
                f"sources {code['source_sha256'][:12]} against {first_code['wmjax']} "
                f"{first_code['source_sha256'][:12]}): merge runs of one commit"
            )
        if here is None or recorded is not here:
            for game, digest in first.provenance["datasets"].items():
                if recorded["datasets"].get(game) != digest:
                    raise ConfigError(
                        f"{path} was trained on another dataset of {game} than {first.path} "
                        "(its manifest's SHA-256 differs): merge runs of one dataset"
                    )
    _check_slices(slices)


def _check_slices(slices: Sequence[_Slice]) -> None:
    """Disjoint slices that cover every replication, laid out with one `per_device`."""
    owner: dict[int, Path] = {}
    for s in slices:
        for r in s.ids:
            if r in owner:
                raise ConfigError(f"replication {r} is in both {owner[r]} and {s.path}")
            owner[r] = s.path
    missing = [r for r in range(slices[0].config.replications) if r not in owner]
    if missing:
        raise ConfigError(
            f"replications {', '.join(map(str, missing))} of {slices[0].config.replications} are "
            f"in none of the runs: train them (--replication-range {missing[0]}:{missing[-1] + 1}) "
            "and merge again"
        )
    per_device = {s.layout.get("per_device") for s in slices}
    if len(per_device) > 1:
        raise ConfigError(
            f"the runs stack {' and '.join(map(str, sorted(per_device)))} members per device "
            "(layout.json): their numbers differ in the last bits; merge runs of one layout"
        )


def merge_runs(
    out: Path,
    runs: Sequence[Path],
    log: Log = print,
    *,
    data_dir: Path | None = None,
    local_devices: int = 1,
) -> ExperimentConfig:
    """Join `runs` into the new run directory `out` (see the module docstring) and return its
    config (`out` as its `out`, no slice, `data_dir` where given); ConfigError (one line) where
    they are not one experiment or `out` exists. `local_devices`: this process's devices (the
    joined layout uses no more). Where `out` already joins the same runs
    (`MERGED_FROM`), it is returned as it is, to be analysed again."""
    out = out.absolute()
    sources = sorted(str(Path(r).absolute()) for r in runs)
    slices = sorted((_Slice(Path(r)) for r in runs), key=lambda s: s.ids.start)
    overrides = {"replication_range": "", "out": str(out)}
    if data_dir is not None:
        overrides["data_dir"] = str(data_dir)
    config = ExperimentConfig.from_dict({**slices[0].recorded, **overrides})
    # the joined run draws the figures, also where the slices were run without them
    config = dataclasses.replace(config, figures=dataclasses.replace(config.figures, enabled=True))
    if _merged_from(out) == sources:  # joined before (an analysis that was stopped): resume it
        log(f"[merge] {out} already joins these runs: analysing it again")
        return config
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"out={str(out)!r} exists and is not empty: choose a new directory")
    check_one_experiment(slices, provenance.current(slices[0].config))
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write_json_atomic(tmp / "config.json", config.to_dict())
    _copy_from_first(slices[0].path, tmp)
    groups: list[list[str]] = []
    for index, s in enumerate(slices):
        _copy_slice(s, tmp, offset=len(groups), index=index)
        groups += s.layout["groups"]
        log(f"[merge] {s.path}: replications {s.ids.start}..{s.ids.stop - 1}")
    layout = {  # devices: at most this machine's, so it can analyse (and grow) the run
        "devices": min([int(s.layout["devices"]) for s in slices] + [local_devices]),
        "per_device": slices[0].layout["per_device"],
        "processes": 1,  # every group has finished: the joined run analyses in one process
        "groups": groups,
    }
    write_json_atomic(tmp / LAYOUT_FILE, layout)
    write_json_atomic(tmp / MERGED_FROM, sources)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.rmdir()  # empty (checked above)
    tmp.rename(out)
    return config


def _copy_slice(s: _Slice, tmp: Path, *, offset: int, index: int) -> None:
    """One run's groups into the joined run `tmp`: its checkpoints and log.jsonl records with
    the group numbers shifted by `offset`, its rewards, exposure parameters and TensorBoard
    events (under `tensorboard/merged<index>/`)."""
    for folder in sorted((s.path / "checkpoints").glob("group*")):
        k = int(folder.name.removeprefix("group"))
        shutil.copytree(folder, tmp / "checkpoints" / f"group{k + offset}")
    for record in read_jsonl(s.path / EPOCH_LOG):
        append_jsonl(tmp / EPOCH_LOG, {**record, "group": record["group"] + offset})
    if (s.path / REWARDS_LOG).exists():
        for record in read_jsonl(s.path / REWARDS_LOG):
            append_jsonl(tmp / REWARDS_LOG, record)
    for name in FROM_EVERY_RUN:
        if (s.path / name).is_dir():
            shutil.copytree(s.path / name, tmp / name, dirs_exist_ok=True)
    if (s.path / "tensorboard").is_dir():
        shutil.copytree(s.path / "tensorboard", tmp / "tensorboard" / f"merged{index}")


def _copy_from_first(source: Path, destination: Path) -> None:
    """V, the latents and replication 0's exposure parameters (`FROM_REPLICATION_0`)."""
    for name in FROM_REPLICATION_0:
        path = source / name
        if path.is_dir():
            shutil.copytree(path, destination / name)
        elif path.is_file():
            shutil.copy2(path, destination / name)
