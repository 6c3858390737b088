"""The one way every `rpf-*` command turns its arguments into a config.

Why one helper: each CLI takes `--config FILE.toml` and `--set section.key=value` on top of
the paper's defaults, and a bad key or value must end the same way everywhere: one line on
stderr naming the command and what was wrong, exit code 2 (argparse's own usage errors use 2
as well).  `parse_config` returns instead of raising SystemExit so that tests can call a
`main(argv)` and read its exit code.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from rpf.common.config import ConfigError, RunConfig, add_config_args, load_config

EXIT_BAD_CONFIG = 2


def config_parser(prog: str, description: str, **kwargs) -> argparse.ArgumentParser:
    """An ArgumentParser with the shared `--config` / `--set` flags already added."""
    parser = argparse.ArgumentParser(prog=prog, description=description, **kwargs)
    add_config_args(parser)
    return parser


def parse_config(parser: argparse.ArgumentParser, argv: Sequence[str] | None,
                 extra_overrides: Sequence[str] | Callable[[argparse.Namespace], Sequence[str]] = ()
                 ) -> tuple[argparse.Namespace, RunConfig | None]:
    """Parse `argv`, then load the config (`extra_overrides` go after the user's `--set`s).

    `extra_overrides` may be a function of the parsed arguments: a command's shorthand flags
    (`--algo dqn` for `--set agent.algo=dqn`) are only known after parsing.
    On a ConfigError prints `PROG: bad config: ...` to stderr and returns (args, None): the
    caller returns EXIT_BAD_CONFIG."""
    args = parser.parse_args(argv)
    extra = extra_overrides(args) if callable(extra_overrides) else extra_overrides
    try:
        cfg = load_config(args.config, [*args.overrides, *extra])
    except ConfigError as e:
        print(f"{parser.prog}: bad config: {e}", file=sys.stderr)
        return args, None
    return args, cfg


def config_error(parser: argparse.ArgumentParser, error: ConfigError) -> int:
    """Report a ConfigError found after parsing (a cross-field check of one command) the same way."""
    print(f"{parser.prog}: bad config: {error}", file=sys.stderr)
    return EXIT_BAD_CONFIG
