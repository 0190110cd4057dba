"""The config's error type, its field checks, and the games it accepts (design §1's sets and any
game ale-py ships)."""

from __future__ import annotations

import difflib
import string

# design §1: the main tasks, Supplement 1's six, and the 13 games the supplements' V sees (the
# paper's sets; any game of `atari_games()` may be a task).
MAIN_GAMES: tuple[str, ...] = ("riverraid", "tutankham", "crazy_climber")
SUPP1_GAMES: tuple[str, ...] = MAIN_GAMES + ("road_runner", "up_n_down", "jamesbond")
ALL_GAMES: tuple[str, ...] = SUPP1_GAMES + (
    "pong",
    "breakout",
    "space_invaders",
    "seaquest",
    "ms_pacman",
    "beam_rider",
    "qbert",
)
PRESETS: tuple[str, ...] = ("smoke", "cpu", "paper")


class ConfigError(ValueError):
    """A user-facing configuration mistake; its message is one line naming the field."""


def _check(condition: bool, field_name: str, allowed: str, value: object) -> None:
    if not condition:
        raise ConfigError(f"{field_name}={value!r} is invalid: allowed {allowed}")


def _check_positive_ints(config: object, section: str, names: tuple[str, ...]) -> None:
    """Each field in `names` of `config` must be an integer >= 1."""
    for name in names:
        value = getattr(config, name)
        _check(value >= 1, f"{section}.{name}", "an integer >= 1", value)


def ale_env_id(game: str) -> str:
    """The gymnasium id ale-py registers for the snake_case ROM id `game`
    (`montezuma_revenge` -> `ALE/MontezumaRevenge-v5`)."""
    from ale_py.registration import rom_id_to_name

    return f"ALE/{rom_id_to_name(game)}-v5"


def atari_games() -> tuple[str, ...]:
    """Every game wmjax can play: the ROMs ale-py ships (`ale_py.roms.get_all_rom_ids()`,
    snake_case) that have a single-player ALE v5 env (four two-player-only ROMs have none)."""
    import ale_py  # importing it registers the ALE envs with gymnasium
    import gymnasium

    return tuple(r for r in ale_py.roms.get_all_rom_ids() if ale_env_id(r) in gymnasium.registry)


def check_game(game: str, field_name: str = "game") -> str:
    """`game` if ale-py ships it (`atari_games`), else a one-line ConfigError naming `field_name`
    and the close matches of a typo. The paper's 13 games are accepted without asking ale-py."""
    if game in ALL_GAMES:
        return game
    known = atari_games()
    if game not in known:
        close = difflib.get_close_matches(game, known, n=3)
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        raise ConfigError(
            f"{field_name}={game!r} is invalid: allowed a snake_case ROM id of ale-py's "
            f"{len(known)} games (e.g. riverraid, ms_pacman, montezuma_revenge){hint}"
        )
    return game


def check_games(field_name: str, games: tuple[str, ...]) -> None:
    """`games` must be a non-empty list of distinct games of `atari_games()`."""
    _check(len(games) > 0, field_name, "a non-empty list of games", games)
    for game in games:
        check_game(game, field_name)
    _check(len(set(games)) == len(games), field_name, "each game at most once", games)


def _check_run_dir_template(out: str) -> None:
    """`out` is a path, optionally with the placeholder `{seed}` (a literal brace doubled)."""
    allowed = (
        "a non-empty path, optionally with the placeholder {seed} (a literal brace as {{ or }})"
    )
    _check(bool(out), "out", allowed, out)
    try:
        names = {name for _, name, _, _ in string.Formatter().parse(out) if name is not None}
        out.format(seed=0)
    except (ValueError, KeyError, IndexError, AttributeError):
        names = {None}
    _check(names <= {"seed"}, "out", allowed, out)
