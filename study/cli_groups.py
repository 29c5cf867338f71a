"""What several command modules share: the command groups (a module that adds `tahsc study power`
or `tahsc subject fit` finds the `study` / `subject` group another module created), the
`--protocol` argument and the `--db` option. The standard library only, so `--help` stays fast."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def command_group(sub: argparse._SubParsersAction, name: str) -> argparse._SubParsersAction:
    """The sub-command group of the top-level command `name` (e.g. ``"study"``), which an earlier
    module registered; raises KeyError when no module registered it."""
    parser = sub.choices[name]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise KeyError(f"tahsc {name} has no sub-commands")


def db_option(parser: argparse.ArgumentParser) -> None:
    """`--db URL`: where a study's rows are (docs/store.md, "Where the rows live")."""
    parser.add_argument(
        "--db",
        default=None,
        metavar="URL",
        help="the study database, e.g. postgresql://lab@db.local/tahsc (default: $TAHSC_DB_URL, "
        "else the SQLite file study.sqlite in --data); the files stay in --data",
    )


def protocol_path(value: str) -> Path:
    """A `--protocol` value: a protocol file, or a shipped protocol by name (`quick`). A value
    that names an existing path, ends in .toml or holds a path separator is a file, which must
    exist."""
    path = Path(value)
    if path.exists() or path.suffix == ".toml" or os.sep in value:
        if not path.exists():
            raise FileNotFoundError(f"protocol file {value} does not exist")
        return path
    from tahsc.protocol.schema import shipped_protocol  # imports the controller's settings (torch)

    return shipped_protocol(value)
