"""`tahsc sim check`: what a stored policy does on the simulator, without training: its testing-epoch
time against the same simulated user unassisted, and whether it pushes the way the user goes in
each direction (`tahsc.simstudy.evaluation.push_along_path`). The check itself is
`tahsc.simstudy.check`; this module is its command-line face.

The scenes are fresh (a simulator seed the training did not use, by default), so the check says how
the policy generalises, not how it did on the episodes it learned from."""

from __future__ import annotations

from pathlib import Path

CHECK_SEED = 1000
"""Default simulator seed of the check: the reproduction's seeds are 0 up to the number of seeds,
so its scenes are new to the policy."""


def sim_check(
    policy: str | Path,
    *,
    episodes: int = 10,
    epochs: int = 5,
    seed: int = CHECK_SEED,
    demos: str | None = None,
    user_model: str = "effort",
) -> dict:
    """Check a policy file on the simulator: `epochs` unassisted and `epochs` assisted testing
    epochs (no noise, no learning), then `episodes` noise-free episodes per direction for the push
    along the path. Returns the figures (JSON-ready)."""
    path = Path(policy)
    if episodes < 1 or epochs < 1:
        raise ValueError("--episodes and --epochs must be at least 1")
    if user_model not in ("effort", "paper"):
        raise ValueError(f"--user-model must be effort or paper, not {user_model!r}")
    if not path.is_file():
        raise FileNotFoundError(f"policy file {path} does not exist")
    if demos is not None and not Path(demos).exists():
        raise FileNotFoundError(f"demo dataset {demos} does not exist")
    from tahsc.simstudy.check import check_policy_file  # deferred: torch, for a fast --help

    return check_policy_file(path, episodes=episodes, epochs=epochs, seed=seed, demos=demos, user_model=user_model)


def describe(figures: dict) -> str:
    """The check in a few lines for the terminal."""
    f, push = figures, figures["push_along_path_n"]
    lines = [
        f"{f['policy']} ({f['task_source']} task source), simulator seed {f['simulator_seed']}, "
        f"{f['user_model']} user model",
        f"epoch time: {f['assisted_epoch_time_s']:.2f} s assisted against {f['unassisted_epoch_time_s']:.2f} s "
        f"unassisted ({100 * f['reduction_vs_unassisted']:.1f}% below; {f['epochs']} epochs each; "
        f"{f['assisted_timeouts']} assisted episodes at the time limit)",
        "push along the path (N, mean +- standard error; > 0 = the way the task goes):",
    ]
    for d in ("+1", "-1"):
        se = "n/a" if push["se"][d] is None else f"{push['se'][d]:.2f}"
        lines.append(
            f"  direction {d}: {push[d]:+.2f} +- {se} "
            f"({push['episodes_positive'][d]:.0%} of {push['episodes']} episodes > 0)"
        )
    return "\n".join(lines)
