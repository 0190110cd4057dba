"""Typed command lines built from the config dataclasses (tyro), with one-line user errors.

A user mistake (unknown flag, bad value, a value a config's validation refuses) exits with status
2 and one line on stderr naming the field and what is allowed; no traceback, no work started.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import sys
import typing
from collections.abc import Sequence
from typing import TypeVar

import tyro

from wmjax.config import PRESETS, ConfigError, ExperimentConfig
from wmjax.config.presets import preset

T = TypeVar("T")

_BOX_CHARS = re.compile(r"[│╭╮╰╯─]+")


_ERROR_FD = [2]


def keep_error_line_on(fd: int) -> None:
    """Write `fail`'s line to `fd` (a copy of the terminal's stderr) where fd 2 has become a
    sink for what libraries' threads print after a failure (`wmjax.infra.checkpoint`)."""
    _ERROR_FD[0] = fd


def fail(message: str, status: int = 2) -> None:
    """Print `error: message` as one line on stderr and exit with `status`. Nothing follows the
    line: what libraries' threads still print while the process ends (orbax's and
    tensorstore's callbacks after a failed write) goes to /dev/null."""
    one_line = " ".join(message.split())
    sys.stderr.flush()
    os.write(_ERROR_FD[0], f"error: {one_line}\n".encode())
    _silence_stderr()
    raise SystemExit(status)


def interactive() -> bool:
    """A Python prompt or a notebook: the session goes on after an error, so keep its stderr."""
    return hasattr(sys, "ps1") or "ipykernel" in sys.modules


def _silence_stderr() -> None:
    if interactive():
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
    except OSError:
        pass


def _one_line_from_tyro(text: str) -> str:
    """tyro prints errors in a box; keep the message, drop the frame and the help pointer."""
    lines = []
    for raw in text.splitlines():
        line = _BOX_CHARS.sub(" ", raw).strip()
        if not line or line.startswith("For full helptext") or line.startswith("usage:"):
            continue
        if line in (
            "Value error",
            "Unrecognized options",
            "Required options",
            "Parsing error",
            "Invalid choice",
        ):
            continue
        lines.append(line)
    message = " ".join(lines)
    # drop tyro's echo of the argument help after the real message
    message = message.split(" Argument helptext:")[0]
    unknown = re.search(r"Unrecognized options: (.*)", message)
    if unknown:
        return f"unknown option(s) {unknown.group(1).strip()}; --help lists the allowed fields"
    # a config's own validation message already names the field
    message = re.sub(r"^Error parsing [^:]+: (?=\S+=.* is invalid)", "", message)
    return message or "invalid command line (see --help)"


def parse(
    cls: type[T], argv: Sequence[str], *, default: T | None = None, prog: str, description: str
) -> T:
    """Parse `argv` into `cls` with tyro; user errors exit 2 with one line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(
                cls, args=list(argv), default=default, prog=prog, description=description
            )
    except SystemExit as exit_:
        if exit_.code in (0, None):
            sys.stderr.write(captured.getvalue())
            raise
        fail(_one_line_from_tyro(captured.getvalue()))
    except ConfigError as error:
        fail(str(error))
    raise AssertionError("unreachable")


def flag_of(field: str, root: type = ExperimentConfig) -> str:
    """The flag tyro gives the field `field` (a dotted path through sections) of the dataclass
    `root` (the run's `ExperimentConfig` unless given): the path with underscores as dashes,
    `flag_of("data.rollouts_per_game") == "--data.rollouts-per-game"`. A ValueError where
    `root` has no such field, so a renamed field fails where its flag is derived instead of
    naming a flag that no longer exists."""
    field_type(field, root)
    return "--" + field.replace("_", "-")


def field_type(field: str, root: type = ExperimentConfig) -> object:
    """The annotation of the field `field` (a dotted path through sections) of `root`; a
    ValueError where there is no such field."""
    section: object = root
    for name in field.split("."):
        if not dataclasses.is_dataclass(section) or name not in {
            f.name for f in dataclasses.fields(section)
        }:
            raise ValueError(f"{field!r} is not a field of {root.__name__}")
        section = typing.get_type_hints(section)[name]
    return section


def peek(argv: Sequence[str], flag: str, default: str, allowed: Sequence[str] | None = None) -> str:
    """The value of `--flag` in argv (or `default`), validated against `allowed` (when given)
    before tyro sees the rest."""
    value = default
    for i, arg in enumerate(argv):
        if arg == f"--{flag}" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(f"--{flag}="):
            value = arg.split("=", 1)[1]
    if allowed is not None and value not in allowed:
        fail(f"{flag}={value!r} is invalid: allowed {' | '.join(allowed)}")
    return value


def preset_name(argv: Sequence[str]) -> str:
    """The `--preset` of argv (default cpu), validated."""
    return peek(argv, "preset", "cpu", PRESETS)


def parse_experiment(
    argv: Sequence[str],
    *,
    default: ExperimentConfig | None = None,
    prog: str = "python -m wmjax.run",
) -> ExperimentConfig:
    """The run's config: `default` (the experiment's config of the --preset; by default the
    main experiment's `preset(--preset)`), then every other flag overriding one field (nested
    fields as --vae.batch-size 64)."""
    return parse(
        ExperimentConfig,
        argv,
        default=preset(preset_name(argv)) if default is None else default,
        prog=prog,
        description="Run a wmjax experiment (presets: smoke | cpu | paper).",
    )
