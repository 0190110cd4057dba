"""The damage sweep: every kind of file a finished `smoke` run and its dataset hold, truncated,
with one byte flipped, or deleted, then the same command run again. Each case must end with
the undamaged run's metrics (the file was regenerated or was only a view) or with one error line
naming the file (docs/reliability.md lists which), never a traceback or a silent difference.

    .venv/bin/python tests/damage_sweep.py            # every case, a table on stdout

`tests/test_damage.py` runs a share of the cases that fits the suite's time.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cli_helpers import run_cli

DAMAGES = ("truncate", "flip", "delete")


@dataclass(frozen=True)
class FileKind:
    """A kind of file: `pick(root)` finds one instance under root (root/run, root/data)."""

    name: str
    pick: Callable[[Path], Path]


def _step_order(path: Path) -> tuple[int, str]:
    prefix = path.name.split(".")[0]
    return (int(prefix) if prefix.isdigit() else -1, path.name)


def _first(pattern: str) -> Callable[[Path], Path]:
    def pick(root: Path) -> Path:
        found = sorted(root.glob(pattern), key=_step_order)
        if not found:
            raise FileNotFoundError(f"no {pattern} under {root}")
        return found[-1]  # the newest step where steps are numbered

    return pick


def _largest_in_newest_step(folder: str) -> Callable[[Path], Path]:
    """The largest file of the newest numbered step folder of `folder` (a checkpoint)."""

    def pick(root: Path) -> Path:
        steps = [p for p in (root / folder).iterdir() if p.is_dir() and p.name.isdigit()]
        newest = max(steps, key=lambda p: int(p.name))
        return max((p for p in newest.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)

    return pick


KINDS = (
    FileKind("config.json", _first("run/config.json")),
    FileKind("layout.json", _first("run/layout.json")),
    FileKind("log.jsonl", _first("run/log.jsonl")),
    FileKind("rewards.jsonl", _first("run/rewards.jsonl")),
    FileKind("metrics.json", _first("run/metrics.json")),
    FileKind("metrics.csv", _first("run/metrics.csv")),
    FileKind("timings.json", _first("run/timings.json")),
    FileKind("report.md", _first("run/report.md")),
    FileKind("figure", _first("run/figures/loss_curves_rep0.png")),
    FileKind("latents", _first("run/latents/riverraid.train.npz")),
    FileKind("latents digest", _first("run/latents/riverraid.train.sha256")),
    FileKind("V checkpoint", _largest_in_newest_step("run/vae")),
    FileKind("V checkpoint manifest", _first("run/vae/*.integrity.json")),
    FileKind("M/C checkpoint", _largest_in_newest_step("run/checkpoints/group0")),
    FileKind("M/C checkpoint manifest", _first("run/checkpoints/group0/*.integrity.json")),
    FileKind("exposure parameters", _largest_in_newest_step("run/exposure_params/with_rehearsal")),
    FileKind(
        "exposure controller", _largest_in_newest_step("run/exposure_controller/with_rehearsal")
    ),
    FileKind("TensorBoard events", _first("run/tensorboard/events.out.tfevents.*")),
    FileKind("dataset manifest", _first("data/riverraid/manifest.json")),
    FileKind("dataset shard", _first("data/riverraid/shard_00000/frames.npy")),
    FileKind("dataset shard meta", _first("data/riverraid/shard_00000/shard.json")),
)


def damage(path: Path, how: str) -> None:
    """Truncate `path` to half its bytes, flip the lowest bit of its middle byte (text stays
    text: a digit becomes another digit), or delete it."""
    if how == "delete":
        path.unlink()
        return
    data = bytearray(path.read_bytes())
    if how == "truncate":
        path.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "flip":
        if data:
            data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
    else:
        raise ValueError(how)


def metrics_digest(run: Path) -> str | None:
    path = run / "metrics.json"
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


@dataclass
class Outcome:
    kind: str
    how: str
    result: str  # "same metrics" | "one error line" | "TRACEBACK" | "SILENT DIFFERENCE" | ...
    detail: str
    seconds: float

    @property
    def ok(self) -> bool:
        return self.result in ("same metrics", "one error line")


def run_case(
    reference: Path, work: Path, kind: FileKind, how: str, expected: str, *, figures: bool = True
) -> Outcome:
    """Copy `reference` (a root with run/ and data/ of a finished smoke run) to `work`, damage
    one file of `kind`, run the same command again (`figures=False`: without drawing the
    figures) and classify what happened."""
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(reference, work)
    (work / "run" / ".lock").unlink(missing_ok=True)
    target = kind.pick(work)
    damage(target, how)
    started = time.perf_counter()
    done = run_cli(work / "run", work / "data", figures=figures)
    seconds = time.perf_counter() - started
    stderr = [line for line in done.stderr.splitlines() if line.strip()]
    if "Traceback" in done.stderr:
        return Outcome(kind.name, how, "TRACEBACK", done.stderr[-600:], seconds)
    if done.returncode == 0:
        same = metrics_digest(work / "run") == expected
        result = "same metrics" if same else "SILENT DIFFERENCE"
        warnings = [line for line in stderr if "warning" in line.lower() or "damaged" in line]
        return Outcome(kind.name, how, result, " | ".join(warnings)[-300:], seconds)
    errors = [line for line in stderr if line.startswith("error: ")]
    named = bool(errors) and (target.name in errors[-1] or target.parent.name in errors[-1])
    if len(errors) == 1 and stderr[-1] == errors[0] and named:
        return Outcome(kind.name, how, "one error line", errors[0], seconds)
    return Outcome(
        kind.name, how, f"UNCLEAR EXIT {done.returncode}", " | ".join(stderr[-3:]), seconds
    )


def reference_run(root: Path) -> str:
    """A finished smoke run in root/run over root/data; returns its metrics digest."""
    done = run_cli(root / "run", root / "data")
    assert done.returncode == 0, done.stderr[-2000:]
    return metrics_digest(root / "run")


def main(argv: list[str]) -> int:
    scratch = Path(argv[0] if argv else "/tmp/wmjax-damage-sweep").absolute()
    first = int(argv[1]) if len(argv) > 1 else 0  # resume a sweep at its case `first`
    reference = scratch / "reference"
    if first == 0 or metrics_digest(reference / "run") is None:
        shutil.rmtree(scratch, ignore_errors=True)
        reference_run(reference)
    expected = metrics_digest(reference / "run")
    outcomes = []
    cases = [(kind, how) for kind in KINDS for how in DAMAGES]
    for kind, how in cases[first:]:
        outcome = run_case(reference, scratch / "case", kind, how, expected)
        outcomes.append(outcome)
        print(
            f"| {outcome.kind} | {how} | {outcome.result} | {outcome.seconds:.0f} s | "
            f"{outcome.detail.replace('|', '/')[:200]} |",
            flush=True,
        )
    bad = [o for o in outcomes if not o.ok]
    print(json.dumps({"cases": len(outcomes), "not ok": len(bad)}))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
