"""The `tahsc` command line. It wires the packages together and holds no logic of its own."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tahsc.study.sim_check import CHECK_SEED, describe, sim_check  # the standard library only


def _cmd_sim_train(args: argparse.Namespace) -> int:
    from tahsc.study.sim_train import sim_train  # deferred: torch costs start-up time (--help)

    summary = sim_train(
        out=Path(args.out),
        seeds=args.seeds,
        epochs=args.epochs,
        processes=args.processes,
        demos=args.demos,
        paper_lr=args.paper_lr,
        task_source=args.task_source,
        first_seed=args.first_seed,
        user_model=args.user_model,
        quiet=args.quiet,
        task_aux_weight=args.task_aux_weight,
    )
    print(json.dumps(summary["figures"], indent=2))
    print(f"wrote {args.out}/curves.csv, summary.json, learning_curves.png, policies/")
    return 0


def _cmd_sim_check(args: argparse.Namespace) -> int:
    figures = sim_check(
        args.policy,
        episodes=args.episodes,
        epochs=args.epochs,
        seed=args.seed,
        demos=args.demos,
        user_model=args.user_model,
    )
    print(describe(figures))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tahsc", description="TAHSC haptic shared control: simulation, studies, reports.")
    sub = p.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="the paper's simulation study")
    simsub = sim.add_subparsers(dest="sim_command", required=True)
    tr = simsub.add_parser("train", help="train the RL-controller on the simulator (the paper's reproduction)")
    tr.add_argument("--seeds", type=int, default=5, help="number of seeds (default 5)")
    tr.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    tr.add_argument("--epochs", type=int, default=25, help="training epochs per seed (default 25)")
    tr.add_argument("--out", default="runs/sim", help="output directory (default runs/sim)")
    tr.add_argument("--processes", type=int, default=None, help="parallel processes (default: CPU count)")
    tr.add_argument("--demos", default=None, help="demonstration dataset (.npz); default: the shipped one")
    tr.add_argument(
        "--paper-lr",
        action="store_true",
        help="use the paper table's learning rates (actor 1e-3, critic 1e-4) instead of 1e-4 / 1e-3",
    )
    tr.add_argument(
        "--task-source",
        choices=["given", "camera"],
        default="given",
        help="task code given by the simulator (default) or decoded from the synthetic camera",
    )
    tr.add_argument(
        "--task-aux-weight",
        type=float,
        default=None,
        help="camera task source: weight of the task head's auxiliary loss (predict where the user "
        "goes; default 100); 0 = the DDPG losses alone, as in the paper",
    )
    tr.add_argument(
        "--user-model",
        choices=["effort", "paper"],
        default="effort",
        help="simulated user: 'effort' (default: pushes harder when held back) or the paper's 'paper' model",
    )
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_sim_train)
    ck = simsub.add_parser(
        "check",
        help="check a stored policy on fresh simulator scenes: its epoch time against "
        "unassisted, and its push along the path in each direction",
    )
    ck.add_argument("policy", help="a policy file (.pt), e.g. runs/sim/policies/seed-0.pt")
    ck.add_argument(
        "--episodes", type=int, default=10, help="noise-free episodes per direction for the push (default 10)"
    )
    ck.add_argument("--epochs", type=int, default=5, help="unassisted and assisted testing epochs (default 5 each)")
    ck.add_argument(
        "--seed",
        type=int,
        default=CHECK_SEED,
        help="simulator seed (default 1000: scenes the reproduction's seeds did not train on)",
    )
    ck.add_argument("--demos", default=None, help="demonstration dataset (.npz); default: the shipped one")
    ck.add_argument(
        "--user-model",
        choices=["effort", "paper"],
        default="effort",
        help="simulated user: 'effort' (default) or the paper's 'paper' model",
    )
    ck.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ck.set_defaults(func=_cmd_sim_check)

    # Later modules may add sub-commands to the groups earlier ones created (study.cli_groups).
    for name in (
        "tahsc.study.study_cmds",
        "tahsc.study.rig_cmds",
        "tahsc.study.report_cmds",
        "tahsc.study.population_cmds",
        "tahsc.study.fit_cmds",
        "tahsc.study.power_cmds",
    ):
        try:
            module = __import__(name, fromlist=["register"])
        except ModuleNotFoundError as e:
            if e.name != name:
                raise
            continue
        module.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"tahsc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a command without its own word on it (`study run` has one)
        print("\ntahsc: interrupted; nothing more was done", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
