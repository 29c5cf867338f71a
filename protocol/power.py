"""The simulation-based power analysis behind `tahsc study power` (docs/power.md): a pool of
simulated subjects run through a protocol once, crash-safe and resumable, and studies of N drawn
from it through the planned test (`analysis.power`).

A pool of M subjects at one spread is one or several simulated studies ("shards") under
``DIR/pool/spread-<S>/shard-<j>/``, each its own study store with its own Subject 0 and K
policy-zero candidates, created by `protocol.study.create_simulated_study` and run (or continued
after an interruption) by `protocol.study.run_simulated_study`, one shard per process. Shard j's
study seed is drawn from (the pool seed, j) by a SeedSequence, so its subjects, drawn with
`rig.simulated_subject.Population(shard seed, spread)`, are independent of every other shard's;
the shard seeds do not depend on the spread, so the pools of several spreads hold the same
people with their between-subject differences scaled. A manifest (``pool.json``) fixes the
settings a pool was made with: a rerun with other settings is refused, not mixed in.

    spec = PoolSpec(protocol_path, size=12, spread=0.0, pz_seeds=3, seed=0)
    episodes = build_pool(spec, "runs/power/pool/spread-0", processes=2)
    result = run_power(PowerRequest(protocol_path, n_values=(3, 6), spreads=(0.0, 1.0), pool=12,
                                    simulations=2000, out=Path("runs/power")))
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from queue import Queue

import numpy as np
import pandas as pd

from tahsc.analysis.design import cell_name
from tahsc.analysis.group import paired_test_name
from tahsc.analysis.null_band import null_band, sign_flip_rates
from tahsc.analysis.power import (
    analytic_power,
    analytic_sensitivity,
    check_request,
    distinct_studies,
    power_figure,
    power_table,
    resample_tests,
    save_figure,
    smallest_n,
    subject_values,
)
from tahsc.analysis.primary import PRIMARY_MEASURE, primary_test, resolve_primary
from tahsc.files import atomic_write
from tahsc.protocol.schema import Protocol, load_protocol, parse_protocol
from tahsc.protocol.study import (
    create_simulated_study,
    load_population_from,
    plan_file,
    run_simulated_study,
    simulated_studies,
    study_progress,
)
from tahsc.rig.simulated_subject import DEFAULT_SPREAD
from tahsc.subjects import open_store
from tahsc.subjects.tables import episodes_table

POOL_FORMAT = "tahsc-power-pool/1"
POOL_STUDY = "pool"
"""The study name of every shard (each shard has its own store)."""
Progress = Callable[[int, int], None]
"""progress(episode slots done over the pool's shards, slots in all)."""
ShouldStop = Callable[[], bool]


@dataclass(frozen=True)
class PoolSpec:
    """What a pool is made of; recorded in its manifest."""

    protocol_path: Path
    """The protocol file the subjects run through."""
    size: int
    """M: subjects in the pool (Subject 0 of each shard not counted)."""
    spread: float
    """Between-subject spread (`[simulation] spread`; 0 = every subject Subject 0's twin)."""
    pz_seeds: int | None = None
    """K: policy-zero candidates each shard trains (None: the protocol's `[policy_zero] seeds`)."""
    seed: int = 0
    """Pool seed: the shards' study seeds derive from it."""
    population_from: str | None = None
    """A directory of fitted subjects the population is drawn around (`protocol.fit`), or None."""


@dataclass(frozen=True)
class Shard:
    """One simulated study of the pool."""

    name: str
    """``shard-00``, ``shard-01``, ...: its directory under the pool's, and the prefix of its
    subjects' codes in the pooled episodes table (``shard-01/S03``)."""
    n_subjects: int
    """Subjects besides its Subject 0."""
    seed: int
    """Its study seed."""


def shard_seed(pool_seed: int, index: int) -> int:
    """The study seed of shard `index`: independent streams per shard, in [0, 2**31)."""
    seq = np.random.SeedSequence([int(pool_seed), int(index), 0x504F4F4C])  # "POOL"
    return int(seq.generate_state(1, dtype=np.uint32)[0] >> 1)


def plan_shards(size: int, n_shards: int, pool_seed: int) -> list[Shard]:
    """M subjects split over `n_shards` studies as evenly as possible (at most one per subject)."""
    n_shards = max(1, min(int(n_shards), int(size)))
    return [
        Shard(f"shard-{j:02d}", size // n_shards + (1 if j < size % n_shards else 0), shard_seed(pool_seed, j))
        for j in range(n_shards)
    ]


def spread_dir(out: str | Path, spread: float) -> Path:
    """``DIR/pool/spread-<S>``: where the pool of one spread lives."""
    return Path(out) / "pool" / f"spread-{spread:g}"


def with_policy_zero_seeds(text: str, k: int, source: str = "<protocol>") -> str:
    """The protocol TOML `text` with ``[policy_zero] seeds = k`` (a line in its `[policy_zero]`
    table, added or replaced; the table is added when missing), validated."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"--pz-seeds must be a whole number >= 1 (policy-zero candidates), got {k!r}")
    line = f"seeds = {k}  # set by tahsc study power (--pz-seeds)"
    lines = text.splitlines()
    head = next((i for i, ln in enumerate(lines) if re.fullmatch(r"\s*\[policy_zero\]\s*(#.*)?", ln)), None)
    if head is None:
        out = text.rstrip("\n") + f"\n\n[policy_zero]\n{line}\n"
    else:
        end = next((i for i in range(head + 1, len(lines)) if re.match(r"\s*\[", lines[i])), len(lines))
        body = [ln for ln in lines[head + 1 : end] if not re.match(r"\s*seeds\s*=", ln)]
        out = "\n".join(lines[: head + 1] + [line] + body + lines[end:]) + "\n"
    if parse_protocol(out, source).policy_zero.seeds != k:
        raise ValueError(
            f"{source}: cannot set its policy-zero candidates (the file sets them in "
            f"a form this command does not edit); set [policy_zero] seeds in the "
            f"file instead"
        )
    return out


def pool_protocol_text(spec: PoolSpec) -> str:
    """The protocol text the pool's shards run: the file's, with `spec.pz_seeds` policy-zero
    candidates when given (None: the file's `[policy_zero] seeds`)."""
    text = Path(spec.protocol_path).read_text(encoding="utf-8")
    parse_protocol(text, str(spec.protocol_path))
    if spec.pz_seeds is None:
        return text
    return with_policy_zero_seeds(text, spec.pz_seeds, str(spec.protocol_path))


def _manifest(spec: PoolSpec, text: str, shards: list[Shard]) -> dict[str, object]:
    return {
        "format": POOL_FORMAT,
        "protocol_file": str(spec.protocol_path),
        "protocol_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "size": spec.size,
        "spread": spec.spread,
        "pz_seeds": spec.pz_seeds,
        "seed": spec.seed,
        "population_from": spec.population_from,
        "shards": [asdict(s) for s in shards],
    }


_COMPARED = ("protocol_sha256", "size", "spread", "pz_seeds", "seed", "population_from")


def check_pool(spec: PoolSpec, directory: str | Path) -> list[Shard] | None:
    """Check, writing nothing, that a pool of `spec` can be made or continued in `directory`:
    the protocol text, and the settings of a pool already there (a rerun with other settings is
    refused). Returns the existing pool's shards, or None for a new pool."""
    directory = Path(directory)
    text = pool_protocol_text(spec)
    manifest_path = directory / "pool.json"
    if not manifest_path.exists():
        if directory.exists() and any(directory.iterdir()):
            raise ValueError(f"{directory} exists and holds no pool manifest (pool.json); give another --out")
        return None
    try:
        old = json.loads(manifest_path.read_text())
    except json.JSONDecodeError:
        old = {}
    if old.get("format") != POOL_FORMAT:
        raise ValueError(f"{manifest_path}: not a {POOL_FORMAT} manifest; give another --out")
    new = _manifest(spec, text, [])
    changed = [k for k in _COMPARED if old.get(k) != new[k]]
    if changed:
        was = ", ".join(
            f"{k.replace('_sha256', ' file')} {old.get(k)!r}" if k != "protocol_sha256" else "another protocol text"
            for k in changed
        )
        raise ValueError(
            f"{directory} holds a pool made with other settings ({was}); rerun with "
            f"those settings to continue it, or give another --out"
        )
    return [Shard(**s) for s in old["shards"]]


def prepare_pool(spec: PoolSpec, directory: str | Path, n_shards: int) -> list[Shard]:
    """Create the pool's shards under `directory` (a new pool: `n_shards` simulated studies), or
    continue the pool already there with the shards it was created with (whatever `n_shards`
    is now). Everything is checked first (`check_pool`): a refused pool writes nothing."""
    directory = Path(directory)
    shards = check_pool(spec, directory)
    text = pool_protocol_text(spec)
    if shards is None:
        shards = plan_shards(spec.size, n_shards, spec.seed)
        directory.mkdir(parents=True, exist_ok=True)
        atomic_write(directory / "protocol.toml", text.encode())
        atomic_write(directory / "pool.json", json.dumps(_manifest(spec, text, shards), indent=2).encode())
    for shard in shards:
        data = directory / shard.name
        if not plan_file(data, POOL_STUDY).exists():
            create_simulated_study(
                data,
                directory / "protocol.toml",
                shard.n_subjects,
                seed=shard.seed,
                study=POOL_STUDY,
                spread=spec.spread,
                population_from=spec.population_from,
            )
    return shards


def pool_slots(directory: str | Path, shards: list[Shard]) -> tuple[int, int]:
    """(episode slots done, slots planned) over the pool's shards."""
    done = total = 0
    for shard in shards:
        plan = simulated_studies(Path(directory) / shard.name)[0]
        with open_store(Path(directory) / shard.name) as store:  # a shard's own SQLite file
            d, t = study_progress(store, POOL_STUDY, list(plan["subjects"]))
        done, total = done + d, total + t
    return done, total


def _one_thread() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    import torch  # deferred: torch costs start-up time

    torch.set_num_threads(1)


def _run_shard(args: tuple[str, str, Queue[tuple[str, int]] | None]) -> dict[str, object]:
    """Worker: run (or continue) one shard, reporting its slots done on the queue."""
    data, name, queue = args
    _one_thread()

    def progress(code: str, record: object, done: int, total: int) -> None:
        if queue is not None:
            queue.put((name, done))

    summary = run_simulated_study(data, study=POOL_STUDY, progress=progress)[0]
    return {"shard": name, "complete": summary.complete, "statuses": summary.statuses}


def run_pool(
    directory: str | Path,
    shards: list[Shard],
    *,
    processes: int = 1,
    progress: Progress | None = None,
    should_stop: ShouldStop | None = None,
) -> list[dict[str, object]]:
    """Run every shard to its end (or continue it), `processes` shards at a time, each process
    on one torch thread; `should_stop` (in-process runs only, processes = 1) stops between
    episodes, as an interruption would. Returns one summary per shard."""
    directory = Path(directory)
    base: dict[str, int] = {}  # the slots each shard had done before this run
    total = 0
    for shard in shards:
        done, slots = pool_slots(directory, [shard])
        base[shard.name], total = done, total + slots
    per_shard: dict[str, int] = {}
    if progress is not None:
        progress(sum(base.values()), total)

    def report(name: str, done: int) -> None:
        per_shard[name] = done
        if progress is not None:
            progress(sum(per_shard.get(s, base[s]) for s in base), total)

    processes = max(1, min(int(processes), len(shards)))
    if processes == 1:
        _one_thread()
        out = []
        for shard in shards:

            def on_progress(code: str, record: object, done: int, total_: int, name: str = shard.name) -> None:
                report(name, done)

            summary = run_simulated_study(
                directory / shard.name, study=POOL_STUDY, progress=on_progress, should_stop=should_stop
            )[0]
            out.append({"shard": shard.name, "complete": summary.complete, "statuses": summary.statuses})
            if not summary.complete:
                break
        return out
    if should_stop is not None:
        raise ValueError("should_stop works in one process only (processes = 1)")
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ctx.Pool(processes, initializer=_one_thread) as pool:
            pending = pool.map_async(
                _run_shard, [(str(directory / s.name), s.name, queue) for s in shards], chunksize=1
            )
            while not pending.ready() or not queue.empty():
                try:
                    name, done = queue.get(timeout=0.2)
                except Exception:  # queue.Empty: nothing reported in the last 0.2 s
                    continue
                report(name, done)
            return pending.get()


def pool_episodes(directory: str | Path, shards: list[Shard]) -> pd.DataFrame:
    """The pool's tidy episodes table: every shard's episodes, subject codes prefixed with the
    shard's name (``shard-01/S03``) so each person has one code across shards."""
    tables = []
    for shard in shards:
        with open_store(Path(directory) / shard.name) as store:  # a shard's own SQLite file
            table = episodes_table(store, POOL_STUDY)
        table["subject"] = shard.name + "/" + table["subject"].astype(str)
        tables.append(table)
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


def build_pool(
    spec: PoolSpec,
    directory: str | Path,
    *,
    processes: int = 1,
    progress: Progress | None = None,
    should_stop: ShouldStop | None = None,
) -> pd.DataFrame:
    """Create (or continue) the pool in `directory` and run it to its end; returns its pooled
    episodes table. Raises RuntimeError when it stopped before the end (run again to continue)."""
    shards = prepare_pool(spec, directory, processes)
    summaries = run_pool(directory, shards, processes=processes, progress=progress, should_stop=should_stop)
    unfinished = [s for s in summaries if not s["complete"]]
    if unfinished or len(summaries) < len(shards):
        raise RuntimeError(f"the pool in {directory} stopped before its end; run the same command again to continue it")
    return pool_episodes(directory, shards)


def pool_spread(protocol: Protocol, spread: float | None) -> float:
    """The spread a pool runs at: the one given, else the protocol's `[simulation] spread`, else
    rig.simulated_subject's default."""
    if spread is not None:
        return float(spread)
    value = protocol.simulation.spread
    return float(DEFAULT_SPREAD if value is None else value)


def protocol_cells(protocol: Protocol) -> set[tuple[str, str]]:
    """The (stage, condition) cells of the test stages a subject of `protocol` goes through."""
    return {
        (stage.name, block.condition)
        for stage in protocol.stages
        if stage.name in ("pre", "post")
        for block in stage.blocks
    }


@dataclass(frozen=True)
class PowerRequest:
    """What `tahsc study power` is asked for."""

    protocol_path: Path
    """The protocol file the pool runs through."""
    n_values: tuple[int, ...]
    """Study sizes N to draw."""
    spreads: tuple[float | None, ...]
    """One pool per spread (None: the protocol's `[simulation] spread`)."""
    pool: int
    """M: subjects per pool."""
    simulations: int
    """R: studies drawn per N."""
    out: Path
    """Output directory: power.csv, power.png, draws.csv, sensitivity.csv, summary.json, pool/."""
    pz_seeds: int | None = None
    """K: policy-zero candidates per shard (None: the protocol's)."""
    seed: int = 0
    """Seed of the pool (its shards' study seeds) and of the draws."""
    population_from: str | None = None
    """A directory of fitted subjects the population is drawn around, or None."""
    processes: int = 1
    """Parallel processes (shards of a new pool; one torch thread each)."""
    contrast: str | None = None
    """The contrast to test (None: the protocol's `[analysis] primary`, else the default)."""


@dataclass(frozen=True)
class PoolFacts:
    """What one spread's pool holds, for the summary."""

    spread: float
    subjects: int
    """Pool subjects with both cells of the contrast."""
    candidates: int
    """Distinct policy-zero policies the pool's subjects met (its shards' candidates)."""
    d_z: float
    """The planned test's d_z over the whole pool (every subject once)."""
    p: float
    """The planned test's p over the whole pool."""
    wall_s: float
    """Wall time of simulating (or continuing) the pool in this run."""


@dataclass(frozen=True)
class PowerResult:
    """What `run_power` found and wrote."""

    table: pd.DataFrame
    """power.csv (`analysis.power.POWER_COLUMNS`)."""
    sensitivity: pd.DataFrame
    """sensitivity.csv: per spread and N the analytic figures beside the simulated power, and at
    spread 0 the band of rates a calibrated test shows on a pool this size
    (`analysis.null_band`)."""
    smallest: pd.DataFrame
    """Per spread the smallest N reaching 80% (`analysis.power.smallest_n`)."""
    distinct: pd.DataFrame
    """Per spread and N how many drawn studies were different sets of subjects."""
    pools: tuple[PoolFacts, ...]
    files: tuple[Path, ...]
    wall_s: float
    """Wall time of the whole run."""


def check_power(request: PowerRequest) -> tuple[Protocol, str, tuple[float, ...]]:
    """Check a power request before anything is written (refusing it with what to do): the
    protocol, the contrast (planned, and its two cells in the protocol's test stages), the study
    sizes against the test's minimum and the pool, the numbers, the pools already in `out`.
    Returns the protocol, the contrast's name and the spreads."""
    protocol = load_protocol(request.protocol_path)
    cells = protocol_cells(protocol)
    contrast = resolve_primary(cells, request.contrast or protocol.analysis.primary)
    missing = [cell_name(c) for c in (contrast.a, contrast.b) if c not in cells]
    if missing:
        held = ", ".join(sorted(cell_name(c) for c in cells)) or "none"
        raise ValueError(
            f"the contrast {contrast.name} needs {' and '.join(missing)}, which "
            f"{Path(request.protocol_path).name}'s test stages do not hold (they "
            f"hold {held}); pick a contrast of those cells or another protocol"
        )
    for name, value, low in (
        ("--pool", request.pool, 1),
        ("--seed", request.seed, 0),
        ("--processes", request.processes, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
    check_request(list(request.n_values), request.simulations, request.pool, test=paired_test_name(PRIMARY_MEASURE))
    if len(set(request.n_values)) != len(request.n_values):
        raise ValueError(f"--n lists a study size twice: {request.n_values}")
    spreads = tuple(pool_spread(protocol, s) for s in request.spreads)
    if not spreads:
        raise ValueError("--spread needs at least one value, e.g. --spread 0,1")
    for spread in spreads:
        if not (math.isfinite(spread) and 0 <= spread <= 10):
            raise ValueError(
                f"--spread must be between 0 and 10 (0 = every subject is Subject "
                f"0's twin, {DEFAULT_SPREAD:g} = the documented population), "
                f"got {spread:g}"
            )
    if len(set(spreads)) != len(spreads):
        raise ValueError(f"--spread lists a spread twice: {', '.join(f'{s:g}' for s in spreads)}")
    if request.population_from is not None:
        load_population_from(request.population_from)
    for spread in spreads:
        check_pool(_spec(request, spread), spread_dir(request.out, spread))
    return protocol, contrast.name, spreads


def _spec(request: PowerRequest, spread: float) -> PoolSpec:
    return PoolSpec(
        Path(request.protocol_path), request.pool, spread, request.pz_seeds, request.seed, request.population_from
    )


def candidates_met(episodes: pd.DataFrame, subjects: list[str]) -> int:
    """How many distinct policy-zero policies (`policy_id` of the policy-zero episodes) the
    pool's `subjects` met."""
    pz = episodes[(episodes["condition"] == "policy-zero") & episodes["subject"].isin(subjects)]
    return int(pz["policy_id"].replace("", np.nan).dropna().nunique())


def run_power(
    request: PowerRequest,
    *,
    on_pool: Callable[[float, int, int], None] | None = None,
    on_tests: Callable[[float, int, int], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> PowerResult:
    """Simulate (or continue) one pool per spread, draw the studies, write the results to
    `request.out`; see `PowerRequest`. on_pool(spread, slots done, slots) and
    on_tests(spread, studies done, studies) report progress."""
    t0 = clock()
    protocol, contrast, spreads = check_power(request)
    out = Path(request.out)
    tables, draws_all, distinct, facts, sens = [], [], [], [], []
    for spread in spreads:
        t1 = clock()
        progress = None if on_pool is None else (lambda d, t, s=spread: on_pool(s, d, t))
        episodes = build_pool(
            _spec(request, spread), spread_dir(out, spread), processes=request.processes, progress=progress
        )
        pool_s = clock() - t1
        whole = primary_test(episodes, primary=contrast)
        values = subject_values(episodes, resolve_primary(set(), contrast))
        subjects = values["subject"].tolist()
        tick = None if on_tests is None else (lambda d, t, s=spread: on_tests(s, d, t))
        draws = resample_tests(
            episodes,
            list(request.n_values),
            simulations=request.simulations,
            seed=request.seed,
            primary=contrast,
            progress=tick,
        )
        table = power_table(draws, pool=len(subjects), spread=spread)
        tables.append(table)
        draws_all.append(draws.assign(spread=spread))
        distinct.append(distinct_studies(draws).assign(spread=spread))
        facts.append(
            PoolFacts(
                spread,
                len(subjects),
                candidates_met(episodes, subjects),
                float(whole["effect_size"]),
                float(whole["p"]),
                pool_s,
            )
        )
        analytic = analytic_power(float(whole["effect_size"]), list(request.n_values))
        nan = np.full(len(table), math.nan)
        band_low = band_high = holds = holds_every = flipped = flip_low = flip_high = nan
        if spread == 0:  # the null: how to read its rate (docs/power.md, "Reading the rate at spread 0")
            sizes, alpha = [int(n) for n in table["n"]], float(table["alpha"].iloc[0])  # the test's alpha
            band = null_band(len(subjects), sizes, simulations=request.simulations, alpha=alpha, seed=request.seed)
            band_low, band_high = band["band_low"].to_numpy(), band["band_high"].to_numpy()
            holds, holds_every = band["ci_holds_alpha"].to_numpy(), band["ci_holds_alpha_every_n"].to_numpy()
            flip_low, flip_high = band["flip_low"].to_numpy(), band["flip_high"].to_numpy()
            differences = (values["value_a"] - values["value_b"]).to_numpy(float)
            flipped = sign_flip_rates(
                differences, sizes, simulations=request.simulations, alpha=alpha, seed=request.seed
            )
        sens.append(
            pd.DataFrame(
                {
                    "spread": spread,
                    "n": table["n"],
                    "d_z_80": analytic_sensitivity(list(request.n_values))["d_z"],
                    "pool_d_z": float(whole["effect_size"]),
                    "analytic_power": analytic["power"],
                    "simulated_power": table["power"],
                    "null_band_low": band_low,
                    "null_band_high": band_high,
                    "null_ci_holds_alpha": holds,
                    "null_ci_holds_alpha_every_n": holds_every,
                    "null_sign_flip_rate": flipped,
                    "null_sign_flip_low": flip_low,
                    "null_sign_flip_high": flip_high,
                }
            )
        )
        # written after every spread: an interrupted run keeps the spreads it finished
        combined = pd.concat(tables, ignore_index=True)
        sensitivity = pd.concat(sens, ignore_index=True)
        files = _write(out, combined, pd.concat(draws_all, ignore_index=True), sensitivity)
        summary = {
            "request": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(request).items()},
            "protocol": protocol.name,
            "contrast": contrast,
            "spreads_done": [f.spread for f in facts],
            "pools": [asdict(f) for f in facts],
            "wall_s": clock() - t0,
        }
        atomic_write(out / "summary.json", json.dumps(summary, indent=2, default=list).encode())
    return PowerResult(
        combined,
        sensitivity,
        smallest_n(combined),
        pd.concat(distinct, ignore_index=True),
        tuple(facts),
        (*files, out / "summary.json"),
        clock() - t0,
    )


def _write(out: Path, table: pd.DataFrame, draws: pd.DataFrame, sensitivity: pd.DataFrame) -> tuple[Path, ...]:
    out.mkdir(parents=True, exist_ok=True)
    files = (out / "power.csv", out / "draws.csv", out / "sensitivity.csv", out / "power.png")
    for path, frame in zip(files, (table, draws, sensitivity)):
        atomic_write(path, frame.to_csv(index=False).encode())
    png = out / "power.png.tmp"
    save_figure(power_figure(table, band=sensitivity), png)
    os.replace(png, files[3])
    return files


__all__ = [
    "POOL_FORMAT",
    "POOL_STUDY",
    "PoolSpec",
    "Shard",
    "build_pool",
    "check_pool",
    "plan_shards",
    "pool_episodes",
    "pool_protocol_text",
    "pool_slots",
    "pool_spread",
    "PoolFacts",
    "PowerRequest",
    "PowerResult",
    "candidates_met",
    "check_power",
    "prepare_pool",
    "protocol_cells",
    "run_power",
    "run_pool",
    "shard_seed",
    "spread_dir",
    "with_policy_zero_seeds",
]
