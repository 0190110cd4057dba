"""The levels of the package, top to bottom: a module may import from its own level and the
levels below it, never from a level above it (checked by `tests/test_layout.py`, an `ast` walk
of every module). Entry points are the top: no library module imports one, and only they may
change the process (`XLA_FLAGS`, signal handlers). docs/layout.md draws the same list."""

LEVELS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("entry points", ("wmjax.run", "wmjax.merge", "wmjax.collect", "wmjax.api", "wmjax")),
    ("experiment definitions", ("experiments",)),
    ("pipeline: the stages of a run", ("wmjax.pipeline",)),
    ("analysis: metrics, claims, report, figures", ("wmjax.analysis",)),
    ("continual loop: schedule, plan, core, shell", ("wmjax.continual",)),
    ("controller C: A2C, distillation, env loop", ("wmjax.controller",)),
    ("methods: what each continual-learning method declares", ("wmjax.methods",)),
    ("world model: V and M training, rehearsal generator", ("wmjax.world_model",)),
    ("data: envs, collection, store, sampling, latents", ("wmjax.data",)),
    ("models: flax networks and pure losses", ("wmjax.models",)),
    ("infrastructure: files, guards, checkpoints, RNG, runtime", ("wmjax.infra",)),
    ("config: dataclasses, presets, the CLI's parser", ("wmjax.config", "wmjax.levels")),
)
"""(name, module prefixes) per level, top first; a module belongs to the longest prefix it
starts with."""

ENTRY_POINTS = LEVELS[0][1]
"""Modules that only a user runs or imports: none of the library imports them."""


def level_of(module: str) -> int:
    """The index in `LEVELS` of `module` (0 is the top); ValueError where no prefix matches."""
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(LEVELS):
        for prefix in prefixes:
            matches = module == prefix or module.startswith(prefix + ".")
            if matches and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    if best is None:
        raise ValueError(f"module {module!r} is in no level of wmjax.levels.LEVELS")
    return best
