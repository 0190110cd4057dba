"""What a run was made from, recorded in its directory (`provenance.json`) so that runs made on
several machines can be told to be one experiment (`wmjax.pipeline.merge`): the code (wmjax's
version and the SHA-256 of its sources and of the experiment definitions) and every game's
dataset (the SHA-256 of its `manifest.json`, which holds each shard's SHA-256).

Written once, when the run first passes its collect stage; a resumed or grown run keeps it.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
from pathlib import Path

from wmjax.config import ExperimentConfig
from wmjax.data.store import MANIFEST
from wmjax.infra.io import DamagedFile, file_sha256, write_json_atomic
from wmjax.pipeline.experiments import EXPERIMENTS_DIR

PROVENANCE = "provenance.json"
PACKAGE_DIR = Path(__file__).resolve().parents[1]


def source_sha256() -> str:
    """The SHA-256 of every .py file of the package and of `experiments/` (relative path and
    bytes, in sorted order): equal exactly where the code is."""
    digest = hashlib.sha256()
    files = [(p.relative_to(PACKAGE_DIR.parent), p) for p in PACKAGE_DIR.rglob("*.py")]
    if EXPERIMENTS_DIR.is_dir():
        files += [(p.relative_to(EXPERIMENTS_DIR.parent), p) for p in EXPERIMENTS_DIR.glob("*.py")]
    for relative, path in sorted(files):
        digest.update(str(relative).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def dataset_digests(config: ExperimentConfig) -> dict[str, str | None]:
    """Per game of the run (V's and M's), the SHA-256 of its dataset manifest (None: absent)."""
    digests: dict[str, str | None] = {}
    for game in dict.fromkeys(config.vae_games + config.tasks):
        path = Path(config.data_dir) / game / MANIFEST
        digests[game] = file_sha256(path) if path.exists() else None
    return digests


def current(config: ExperimentConfig) -> dict:
    """The provenance of a run of `config` made here and now."""
    try:
        version = importlib.metadata.version("wmjax")
    except importlib.metadata.PackageNotFoundError:  # sources on the path, not installed
        version = "unknown"
    return {
        "code": {"wmjax": version, "source_sha256": source_sha256()},
        "datasets": dataset_digests(config),
    }


def record(config: ExperimentConfig, out: Path) -> None:
    """Write `out/provenance.json` unless the run already records one."""
    if not (out / PROVENANCE).exists():
        write_json_atomic(out / PROVENANCE, current(config))


def read(out: Path) -> dict | None:
    """The provenance a run directory records; None where it has none (a run made before wmjax
    recorded it), DamagedFile (one line) where it cannot be read."""
    path = out / PROVENANCE
    if not path.exists():
        return None
    try:
        recorded = json.loads(path.read_text())
        _ = recorded["code"]["source_sha256"], dict(recorded["datasets"])
        return recorded
    except (ValueError, UnicodeDecodeError, KeyError, TypeError) as error:
        raise DamagedFile(
            f"{path} is damaged ({type(error).__name__}): it records the code and data the run "
            "was made from"
        ) from None
