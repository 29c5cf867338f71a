"""`tahsc population ...`: the simulated population's personalization ceiling. Parsing and
printing only; the ceiling is `protocol.ceiling` (docs/population.md)."""

from __future__ import annotations

import argparse
import sys

from tahsc.study.cli_groups import protocol_path


def register(sub: argparse._SubParsersAction) -> None:
    pop = sub.add_parser("population", help="the simulated population: how much personal assistance could matter")
    popsub = pop.add_subparsers(dest="population_command", required=True)
    ce = popsub.add_parser(
        "ceiling",
        help="per simulated subject, the epoch time with no assistance, an ideal field along Subject 0's "
        "path and one along their own path: the most a personal policy could gain",
    )
    ce.add_argument(
        "--protocol",
        default="personalization",
        help="protocol file, or a shipped one by name (default: personalization); its episode "
        "settings, population seed and spread are used",
    )
    ce.add_argument("--subjects", type=int, default=8, help="subjects S01..SN (default 8)")
    ce.add_argument(
        "--spread",
        type=float,
        default=None,
        help="population spread: 0 = every subject is Subject 0's twin, 1 = the documented "
        "population (default: the protocol's [simulation] spread)",
    )
    ce.add_argument("--seed", type=int, default=None, help="population seed (default: the protocol's seed)")
    ce.add_argument("--epochs", type=int, default=None, help="epochs per assistance and subject (default 10)")
    ce.add_argument(
        "--population-from",
        default=None,
        help="draw the subjects around the fitted subjects in this directory (tahsc subject fit)",
    )
    ce.add_argument("--out", default=None, help="write DIR/ceiling.csv and DIR/ceiling.png")
    ce.set_defaults(func=_cmd_ceiling)


def _fitted(directory: str | None) -> tuple:
    if directory is None:
        return ()
    try:
        from tahsc.protocol.fit import load_fitted
    except ModuleNotFoundError as e:
        if e.name != "tahsc.protocol.fit":
            raise
        raise RuntimeError(
            "--population-from needs fitted subjects (tahsc subject fit), which this "
            "installation cannot read yet; leave --population-from out"
        ) from None
    return tuple(load_fitted(directory))


def _cmd_ceiling(args: argparse.Namespace) -> int:
    from tahsc.protocol.ceiling import DEFAULT_EPOCHS, ceiling_table, write_ceiling
    from tahsc.protocol.schema import load_protocol

    if args.subjects < 1:
        raise ValueError(f"--subjects must be at least 1, got {args.subjects}")
    if args.spread is not None and not args.spread >= 0:
        raise ValueError(
            f"--spread must be 0 or more (0 = every subject is Subject 0's twin, "
            f"1 = the documented population), got {args.spread:g}"
        )
    epochs = DEFAULT_EPOCHS if args.epochs is None else args.epochs
    if epochs < 1:
        raise ValueError(f"--epochs must be at least 1, got {epochs}")
    protocol = load_protocol(protocol_path(args.protocol))
    around = _fitted(args.population_from)
    seed = protocol.seed if args.seed is None else args.seed

    def progress(done: int, total: int) -> None:
        print(f"\r  subject {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    table = ceiling_table(
        protocol, args.subjects, args.spread, seed=seed, epochs=epochs, around=around, progress=progress
    )
    spread = float(table["spread"].iloc[0])
    print(
        f"personalization ceiling: protocol {protocol.name}, population seed {seed}, spread {spread:g}, "
        f"{epochs} epochs per assistance (mean epoch time, s)"
    )
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    gain = table["personal_gain_s"]
    print(
        f"personal gain (Subject 0's field minus own field): median {gain.median():+.3f} s per epoch, "
        f"{int((gain >= 0.2).sum())} of {len(gain)} subjects at 0.2 s or more"
    )
    if args.out:
        csv, png = write_ceiling(table, args.out)
        print(f"wrote {csv} and {png}")
    return 0
