"""`tahsc study power`: the simulation-based power analysis (protocol.power, analysis.power);
parsing and printing only (docs/power.md)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm import tqdm

from tahsc.study.cli_groups import command_group, protocol_path

if TYPE_CHECKING:
    from tahsc.protocol.power import PowerResult


def register(sub: argparse._SubParsersAction) -> None:
    power = command_group(sub, "study").add_parser(
        "power",
        help="simulation-based power of the planned test: a pool of simulated subjects "
        "run once through the protocol, studies of N drawn from it (docs/power.md)",
    )
    power.add_argument(
        "--protocol",
        default="personalization-quick",
        help="protocol name or file (default: the shipped personalization-quick)",
    )
    power.add_argument("--n", default="3,4,6,8,12", help="study sizes N, comma-separated (default 3,4,6,8,12)")
    power.add_argument(
        "--spread",
        default=None,
        help="between-subject spread(s), comma-separated, one pool each "
        "(e.g. 0,1; 0 = every subject Subject 0's twin, the null; "
        "default: the protocol's)",
    )
    power.add_argument(
        "--pool", type=int, default=12, help="M: simulated subjects per pool (default 12; at least the largest N)"
    )
    power.add_argument(
        "--pz-seeds",
        type=int,
        default=None,
        help="K: policy-zero candidates per pool shard (default: the protocol's [policy_zero] seeds)",
    )
    power.add_argument("--simulations", type=int, default=2000, help="R: studies drawn per N (default 2000)")
    power.add_argument("--seed", type=int, default=0, help="seed of the pool and the draws (default 0)")
    power.add_argument(
        "--out",
        required=True,
        help="output directory (power.csv, power.png, pool/; rerun to continue an interrupted pool)",
    )
    power.add_argument(
        "--population-from",
        default=None,
        help="directory of fitted subjects (tahsc subject fit) to draw the pool around",
    )
    power.add_argument(
        "--contrast",
        default=None,
        help="contrast to test, e.g. 'post:own vs post:policy-zero' (default: the protocol's [analysis] primary)",
    )
    power.add_argument(
        "--processes", type=int, default=None, help="parallel processes for a new pool's shards (default: CPU count)"
    )
    power.add_argument("--quiet", action="store_true", help="no progress bars")
    power.set_defaults(func=_cmd_study_power)


def _numbers(text: str, kind: type, option: str) -> tuple:
    try:
        values = tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        what = "whole numbers" if kind is int else "numbers"
        raise ValueError(
            f"{option} takes {what} separated by commas, e.g. {'3,4,6' if kind is int else '0,1'}; got {text!r}"
        ) from None
    if kind is float and not all(math.isfinite(v) for v in values):
        raise ValueError(f"{option} takes finite numbers, got {text!r}")
    return values


class _Bars:
    """tqdm bars: one over a pool's episode slots, one over the drawn studies."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bars: dict[str, tqdm] = {}

    def update(self, key: str, desc: str, unit: str, done: int, total: int) -> None:
        if self.quiet:
            return
        bar = self.bars.get(key)
        if bar is None:
            bar = self.bars[key] = tqdm(total=total, initial=done, unit=unit, desc=desc, dynamic_ncols=True)
        bar.n = done
        bar.refresh()
        if done >= total:
            bar.close()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


def _cmd_study_power(args: argparse.Namespace) -> int:
    from tahsc.protocol.power import PowerRequest, run_power

    request = PowerRequest(
        protocol_path=protocol_path(args.protocol),
        n_values=_numbers(args.n, int, "--n"),
        spreads=(None,) if args.spread is None else _numbers(args.spread, float, "--spread"),
        pool=args.pool,
        simulations=args.simulations,
        out=Path(args.out),
        pz_seeds=args.pz_seeds,
        seed=args.seed,
        population_from=args.population_from,
        processes=args.processes or os.cpu_count() or 1,
        contrast=args.contrast,
    )
    bars = _Bars(args.quiet)
    try:
        result = run_power(
            request,
            on_pool=lambda s, d, t: bars.update(f"pool {s:g}", f"pool, spread {s:g}", "episode", d, t),
            on_tests=lambda s, d, t: bars.update(f"tests {s:g}", f"studies, spread {s:g}", "study", d, t),
        )
    except KeyboardInterrupt:
        raise RuntimeError(
            f"interrupted: the pool so far is kept in {args.out}/pool; run the same command again to continue it"
        ) from None
    finally:
        bars.close()
    print(describe(result))
    return 0


def _against(rate: float, low: float, high: float) -> str:
    """Where a rate falls against its band: inside, below or ABOVE (capitals: the null is suspect)."""
    return "inside" if low <= rate <= high else ("below" if rate < low else "ABOVE")


def describe(result: PowerResult) -> str:
    """The printed summary of a `protocol.power.PowerResult`."""
    lines = []
    table = result.table
    contrast = "; ".join(sorted(table["contrast"].unique()))
    test = "; ".join(sorted(table["test"].unique()))
    alpha = float(table["alpha"].iloc[0])
    lines.append(f"{contrast}, {test}, alpha {alpha:g}; {int(table['simulations'].iloc[0])} drawn studies per N")
    for facts in result.pools:
        lines.append(
            f"spread {facts.spread:g}: pool of {facts.subjects} subjects "
            f"({facts.candidates} policy-zero candidates met), whole pool d_z = "
            f"{facts.d_z:+.2f} (p = {facts.p:.3g}); simulated in {facts.wall_s:.0f} s"
        )
        rows = table[table["spread"] == facts.spread]
        dist = result.distinct[result.distinct["spread"] == facts.spread].set_index("n")
        sens = result.sensitivity[result.sensitivity["spread"] == facts.spread].set_index("n")
        null = facts.spread == 0
        header = "    N   power  95% CI           distinct  analytic at pool d_z  d_z for 80%"
        lines.append(
            header + ("  null band (exact test)  its CI holds alpha  random signs [normal sizes]" if null else "")
        )
        for _, r in rows.iterrows():
            n = int(r["n"])
            line = (
                f"  {n:3d}   {r['power']:.3f}  [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
                f"   {int(dist.loc[n, 'distinct']):6d}  {sens.loc[n, 'analytic_power']:20.3f}"
                f"  {sens.loc[n, 'd_z_80']:11.2f}"
            )
            if null:
                low, high = float(sens.loc[n, "null_band_low"]), float(sens.loc[n, "null_band_high"])
                flip = float(sens.loc[n, "null_sign_flip_rate"])
                f_low, f_high = float(sens.loc[n, "null_sign_flip_low"]), float(sens.loc[n, "null_sign_flip_high"])
                line += (
                    f"  [{low:.3f}, {high:.3f}] {_against(float(r['power']), low, high):6s}"
                    f"  {float(sens.loc[n, 'null_ci_holds_alpha']):17.0%}"
                    f"  {flip:12.3f} [{f_low:.3f}, {f_high:.3f}] {_against(flip, f_low, f_high)}"
                )
            lines.append(line)
        best = result.smallest[result.smallest["spread"] == facts.spread].iloc[0]
        if math.isnan(best["n"]):
            top = rows.sort_values("n").iloc[-1]
            lines.append(f"  80% power not reached up to N = {int(top['n'])} (power {top['power']:.3f})")
        else:
            lines.append(
                f"  smallest N reaching 80%: {int(best['n'])} (power {best['power']:.3f}, "
                f"95% CI [{best['ci_low']:.3f}, {best['ci_high']:.3f}])"
            )
        if null:
            every = float(sens["null_ci_holds_alpha_every_n"].iloc[0])
            lines.append(
                "  spread 0 is the null (own and policy-zero exchangeable): the power above is the type-I error rate\n"
                f"  of this pool; the null band is where 95% of pools of {facts.subjects} put it for an exact test\n"
                "  (1 pool in 20 lands outside it by chance; below it: the planned test is conservative on\n"
                "  these differences; above it: suspect the null, e.g. own and policy-zero trained differently).\n"
                "  The 95% CI covers the drawn studies, not the pool: an exact test's CI holds alpha at that N on\n"
                f"  the share of pools shown, and at every N at once on {every:.0%} of pools of {facts.subjects}.\n"
                "  Random signs give the pool's own sizes of difference no effect, taking its luck away; below\n"
                "  the band normal sizes give, the test is conservative on differences shaped like these\n"
                "  (docs/power.md, 'Reading the rate at spread 0')"
            )
    lines.append(f"wrote {', '.join(str(f) for f in result.files)} ({result.wall_s:.0f} s)")
    return "\n".join(lines)
