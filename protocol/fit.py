"""A fitted twin of a recorded subject: the simulated user's traits (`rig.simulated_subject.
SubjectTraits`) estimated from what the study recorded of that subject (docs/fit.md).

System identification of the simulated user (rig/sim.py `SimulatedUser`, eqs. 12-16 with the
effort and stiffening deviations):

    v_t = (K_n e_t a_t + k_s L f_t) / (1 + stiffening c_t) + eps_t,   eps_t ~ N(0, tremor_mm_s^2 I)

a_t = target_t - p_{t-1} the aim at the demonstration sample `step` ahead of the nearest one
(eqs. 12-13), e_t the effort, f_t the recorded assistive force, L the length unit, c_t the
low-passed force perpendicular to a_t, and K_n = k_u(n) k_s the free-motion gain after n
episodes (the practice effect, `SubjectTraits.k_u_after`). Given the demonstrations the subject
recorded in familiarization, a_t, e_t and c_t follow from the recorded positions, so:

- demonstration style and route: read off the recorded demonstrations (`demo_style`);
- K_n per unassisted episode, and the demonstration it followed: least squares on the per-step
  velocity residuals (`fit_episode`); tremor_mm_s: the residuals' standard deviation;
- practice (k_u k_s, practice_gain, practice_episodes): the curve K_n = K_0 (1 + g (1 - exp(-n /
  tau))) through the episodes' K_n, weighted as the per-step least squares weights them; tau is
  kept at Subject 0's unless the episodes show the curve's bend (`practice_curve`);
- k_s and stiffening: in free motion k_s only enters through K = k_u k_s; the episodes with a
  recorded assistive force (a known input) separate them (`compliance`, nonlinear least
  squares); without any, they keep Subject 0's values and the fit says so.

The fit reads the store (never writes it) and is stored as DIR/fits/<study>/<code>.json
(`save_fit`); `load_fitted(dir)` gives the fitted traits for `--population-from DIR`.
`python -m protocol.fit recovery --subjects 12` runs the parameter-recovery check.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from dataclasses import asdict, dataclass, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize, stats

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.controller.noise import ARProcess
from tahsc.files import atomic_write, code_version, sha256_hex
from tahsc.protocol.engine_state import DemosRef, EngineState
from tahsc.protocol.plan import ROLE_SUBJECT, plan_slots, subject_index, subject_plan
from tahsc.protocol.schema import Protocol, load_protocol, parse_protocol, shipped_protocol
from tahsc.rig.demos import DemoSet, DemoStyle, TaskGeometry, speed_profile
from tahsc.rig.sim import SimConfig
from tahsc.rig.simulated_subject import Population, SimulatedSubject, SubjectTraits
from tahsc.subjects import NotFoundError, Store, open_store
from tahsc.subjects.tables import episodes_table, samples_table
from tahsc.vocabulary import Samples

FIT_FORMAT = "tahsc-subject-fit/1"
FITS_DIR = "fits"
"""Fits live in <data dir>/fits/<study>/<code>.json."""
MIN_UNASSISTED_EPISODES = 8
"""The practice curve has three parameters; 8 episodes leave 5 degrees of freedom to judge it,
and the twin check compares at least 4 unassisted epochs."""
TWIN_REPLICATES = 10
"""How many times the twin runs the recorded unassisted schedule for the twin check."""
UNASSISTED = "none"
"""The condition of the episodes without assistance (docs/data-tables.md)."""
FITTED_TRAITS = (
    "k_u",
    "k_s",
    "stiffening",
    "tremor_mm_s",
    "practice_gain",
    "practice_episodes",
    "style.height_mm",
    "style.side_mm",
    "style.back_height_mm",
    "style.back_side_mm",
    "style.duration_s",
    "style.duration_sd_s",
    "style.speed_floor",
    "style.variability_mm",
    "style.endpoint_sd_mm",
    "style.tremor_mm",
)
"""The traits the fit estimates (style.* are the DemoStyle fields)."""


# ---- typed results -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Recording:
    """What the fit needs of one episode: its direction, practice count and samples."""

    episode_id: int
    """The episode in the store (0 for episodes not from a store)."""
    direction: int
    """+1 or -1."""
    episodes_done: int
    """Non-failed episodes done in the session before it."""
    demos: int
    """Which demonstration set (index into `Recordings.demo_sets`) the session recorded."""
    position_mm: np.ndarray
    """(T, 3) haptic tip positions after each step."""
    velocity_mm_s: np.ndarray
    """(T, 3) haptic tip velocities of each step."""
    force_n: np.ndarray
    """(T, 3) assistive force rendered at each step."""
    duration_s: float
    """The episode's duration as recorded."""
    epoch: tuple[int, str, int, int]
    """(session, stage, block, epoch): the two episodes of one epoch share it."""


@dataclass(frozen=True)
class Recordings:
    """A subject's recorded demonstrations and episodes, as the fit reads them."""

    demo_sets: tuple[DemoSet, ...]
    """The demonstrations recorded in familiarization, one set per session."""
    unassisted: tuple[Recording, ...]
    """Non-failed episodes without assistance (familiarization and the `none` test blocks)."""
    assisted: tuple[Recording, ...]
    """Non-failed episodes with a recorded assistive force (for k_s and stiffening only)."""
    sim: SimConfig
    """The study's simulator settings (look-ahead, effort gain, dt, length unit)."""
    episode: EpisodeConfig
    """The study's episode settings (time limit, teleoperation map) for the twin check."""
    duration_scale: float = 1.0
    """The protocol's demo-duration scale the simulated subjects were recorded with (1 for people)."""


@dataclass(frozen=True)
class Design:
    """One episode's regressors for the demonstration it followed best (each (T, 3))."""

    drive: np.ndarray
    """The user's drive e_t (target_t - p_{t-1}), mm: the velocity is K times it in free motion."""
    push: np.ndarray
    """L f_t: the assistive force in velocity units per unit k_s, mm."""
    cocontraction: np.ndarray
    """(T,) the low-passed force perpendicular to the intended motion (rig/sim.py), force units."""
    velocity: np.ndarray
    """The recorded velocities, mm/s."""


@dataclass(frozen=True)
class EpisodeFit:
    """One episode's per-step least squares."""

    episode_id: int
    """The episode in the store (0 for episodes not from a store)."""
    direction: int
    """+1 or -1."""
    episodes_done: int
    """Non-failed episodes the subject had done in the session before this one (practice)."""
    demo: int
    """Index (within the direction's demonstrations) of the demonstration it followed best."""
    k: float
    """Free-motion gain K_n = k_u(n) k_s of this episode (1/s)."""
    weight: float
    """Sum of squares of the drive regressor (what the practice curve weights K_n by)."""
    rss: float
    """Residual sum of squares of the velocities, (mm/s)^2."""
    tss: float
    """Total sum of squares of the velocities around their per-axis mean, (mm/s)^2."""
    steps: int
    """Control steps (each gives three velocity components)."""
    design: Design
    """The regressors of the chosen demonstration."""


@dataclass(frozen=True)
class TwinCheck:
    """The fitted twin's unassisted epoch times against the recorded ones."""

    recorded_epochs: int
    """Recorded unassisted epochs (both episodes non-failed)."""
    twin_epochs: int
    """Epochs the twin ran (the recorded schedule, `TWIN_REPLICATES` times)."""
    recorded_mean_s: float
    """Mean recorded epoch time, s."""
    recorded_sd_s: float
    """Standard deviation of the recorded epoch times, s."""
    twin_mean_s: float
    """Mean epoch time of the twin, s."""
    twin_sd_s: float
    """Standard deviation of the twin's epoch times, s."""
    ks_statistic: float
    """Two-sample Kolmogorov-Smirnov D, recorded against twin."""
    ks_p: float
    """Its p value (small: the twin's epoch times are distributed unlike the recorded ones)."""


@dataclass(frozen=True)
class TraitsFit:
    """The traits fitted to a subject's recordings, before the twin check."""

    traits: SubjectTraits
    """The fitted traits."""
    standard_errors: dict[str, float | None]
    """Approximate standard error per fitted trait (None: no error estimate)."""
    notes: tuple[str, ...]
    """What could not be identified, and what was assumed instead."""
    velocity_r2: float
    """Share of the unassisted velocities' variance (around their per-axis means) explained."""
    steps: int
    """Unassisted control steps fitted."""


@dataclass(frozen=True)
class SubjectFit:
    """A stored fit: the traits, how well they fit, and what they were fitted from."""

    study: str
    """Study name."""
    subject: str
    """Pseudonymous subject code."""
    traits: SubjectTraits
    """The fitted traits (the twin)."""
    standard_errors: dict[str, float | None]
    """Approximate standard error per fitted trait (None: no error estimate)."""
    notes: tuple[str, ...]
    """What could not be identified, and what was assumed instead."""
    velocity_r2: float
    """Share of the unassisted velocities' variance the model explains."""
    residual_sd_mm_s: float
    """Standard deviation of the per-step velocity residuals (= fitted tremor_mm_s)."""
    steps: int
    """Unassisted control steps fitted."""
    unassisted_episodes: tuple[int, ...]
    """Store ids of the unassisted episodes used."""
    assisted_episodes: tuple[int, ...]
    """Store ids of the assisted episodes used for k_s and stiffening."""
    demos: tuple[str, ...]
    """The demonstration files used (paths relative to the data dir)."""
    twin: TwinCheck
    """The twin check."""
    code_version: str
    """tahsc version that made the fit."""
    fitted_at: str
    """ISO 8601 UTC time of the fit."""

    def to_json(self) -> str:
        d = asdict(self)
        d["traits"] = self.traits.to_dict()
        return json.dumps({"format": FIT_FORMAT, **d}, indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "<fit>") -> SubjectFit:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{source}: not a subject fit file (invalid JSON: {e})") from None
        if not isinstance(d, dict) or d.get("format") != FIT_FORMAT:
            raise ValueError(
                f"{source}: not a subject fit file (format {FIT_FORMAT}); write one with `tahsc subject fit`"
            )
        try:
            traits = SubjectTraits.from_dict(d["traits"])
            twin = TwinCheck(**d["twin"])
            kw = {f.name: d[f.name] for f in fields(cls) if f.name not in ("traits", "twin")}
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(
                f"{source}: damaged subject fit file ({e}); fit the subject again with `tahsc subject fit`"
            ) from None
        for name in ("notes", "unassisted_episodes", "assisted_episodes", "demos"):
            kw[name] = tuple(kw[name])
        return cls(traits=traits, twin=twin, **kw)


# ---- the model ---------------------------------------------------------------------------------
def user_drive(demo_mm: np.ndarray, p_prev_mm: np.ndarray, sim: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """(drive, aim) at each step, mm: aim = target_t - p_{t-1} (eqs. 12-13), drive = e_t aim with
    the effort e_t of rig/sim.py. In free motion the velocity is K times the drive (eqs. 14-15)."""
    d = np.asarray(demo_mm, dtype=np.float64)
    diff = d[None, :, :] - p_prev_mm[:, None, :]
    nearest = np.argmin(np.einsum("tij,tij->ti", diff, diff), axis=1)  # eq. 12
    aim = d[np.minimum(nearest + sim.step, len(d) - 1)] - p_prev_mm  # eq. 13
    effort = np.ones(len(p_prev_mm))
    if sim.effort_gain > 0.0:
        e, best, g = 1.0, 0, sim.effort_gain * sim.dt_s
        for t, i in enumerate(nearest):
            if i > best:
                best, e = int(i), max(1.0, e - g)
            else:
                e += g
            effort[t] = e
    return effort[:, None] * aim, aim


def cocontraction(force_n: np.ndarray, aim_mm: np.ndarray, sim: SimConfig) -> np.ndarray:
    """The user's co-contraction at each step (rig/sim.py, `SimConfig.stiffening`): the force
    perpendicular to the aim, low-passed over `stiffening_time_s`."""
    norm2 = np.einsum("ij,ij->i", aim_mm, aim_mm)
    along = np.where(norm2 > 1e-18, np.einsum("ij,ij->i", force_n, aim_mm) / np.maximum(norm2, 1e-300), 0.0)
    perp = np.linalg.norm(force_n - along[:, None] * aim_mm, axis=1)
    tau = sim.stiffening_time_s
    rate = min(1.0, sim.dt_s / tau) if tau > 0 else 1.0
    out, c = np.empty(len(perp)), 0.0
    for t, x in enumerate(perp):
        c += rate * (x - c)
        out[t] = c
    return out


def design(rec: Recording, demo_mm: np.ndarray, sim: SimConfig) -> Design:
    """The episode's regressors if the subject followed this demonstration."""
    v = rec.velocity_mm_s
    drive, aim = user_drive(demo_mm, rec.position_mm - v * sim.dt_s, sim)  # eq. 16 backwards
    push = sim.length_unit_mm * rec.force_n
    c = cocontraction(rec.force_n, aim, sim) if np.any(push != 0.0) else np.zeros(len(v))
    return Design(drive, push, c, v)


def fit_episode(rec: Recording, demos: DemoSet, sim: SimConfig) -> EpisodeFit:
    """Least squares of the recorded velocities on the user drive for every demonstration of the
    episode's direction; the best-fitting one is kept. With an assistive force the regressors
    are the drive, L f and (linearised stiffening) -c v: a first pick of the demonstration,
    which `compliance` revisits with the full model."""
    v = rec.velocity_mm_s
    tss = float(((v - v.mean(axis=0)) ** 2).sum())
    best: EpisodeFit | None = None
    for j, demo in enumerate(demos.of_direction(rec.direction)):
        d = design(rec, demo.haptic_mm, sim)
        u = d.drive.reshape(-1)
        if np.any(d.push != 0.0):
            x = np.column_stack([u, d.push.reshape(-1), -(d.cocontraction[:, None] * v).reshape(-1)])
            coef, *_ = np.linalg.lstsq(x, v.reshape(-1), rcond=None)
            k = float(coef[0])
            rss = float(((v.reshape(-1) - x @ coef) ** 2).sum())
        else:
            k = float(u @ v.reshape(-1)) / max(float(u @ u), 1e-12)
            rss = float(((v.reshape(-1) - k * u) ** 2).sum())
        if best is None or rss < best.rss:
            best = EpisodeFit(rec.episode_id, rec.direction, rec.episodes_done, j, k, float(u @ u), rss, tss, len(v), d)
    if best is None:
        raise ValueError(
            f"the recorded demonstrations have none in direction {rec.direction:+d}; "
            "the subject's familiarization is incomplete"
        )
    return best


@dataclass(frozen=True)
class PracticeFit:
    """K_n = k0 (1 + gain (1 - exp(-n / episodes))) fitted to the episodes' K_n."""

    k0: float
    """Free-motion gain k_u k_s before any practice (1/s)."""
    gain: float
    """Relative growth of the gain after many episodes."""
    episodes: float
    """E-folding number of episodes of the practice effect."""
    episodes_fitted: bool
    """False: the episodes did not show the curve's bend (`bend_p` >= 0.05), so `episodes` was
    kept at its default and only k0 and the gain were fitted."""
    bend_p: float
    """F test of the three-parameter curve against `episodes` fixed at its default."""
    se: tuple[float | None, float | None, float | None]
    """Approximate standard errors of k0, gain, episodes (None: not estimated)."""
    rss: float
    """Residual sum of squares of the per-step velocities with this curve."""

    def k(self, episodes_done: int | np.ndarray) -> np.ndarray:
        """K after that many episodes."""
        n = np.asarray(episodes_done, dtype=np.float64)
        return self.k0 * (1.0 + self.gain * (1.0 - np.exp(-n / self.episodes)))


def _standard_errors(sol: optimize.OptimizeResult, sigma2: float) -> list[float | None]:
    """Standard errors from the Jacobian at the solution, (J^T J)^-1 sigma^2 (None: singular)."""
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2
    except np.linalg.LinAlgError:
        return [None] * len(sol.x)
    return [float(math.sqrt(c)) if np.isfinite(c) and c >= 0 else None for c in np.diag(cov)]


def practice_curve(fits: list[EpisodeFit], *, default_episodes: float = 60.0, alpha: float = 0.05) -> PracticeFit:
    """The practice curve through the episodes' K_n. Weighting each K_n by its regressor's sum of
    squares makes this the per-step least squares with one curve instead of one K per episode.

    How fast practice builds up shows only in the curve's bend: with the episodes at practice
    counts well below the e-folding count, the curve is a straight line and gain and count trade
    off. The three-parameter curve is kept only if it fits the K_n better than the curve with
    the count at `default_episodes` (F test at `alpha`, the residual variance from the episodes'
    scatter around the curve, so it holds when episodes vary more than the tremor explains)."""
    n = np.array([f.episodes_done for f in fits], dtype=np.float64)
    k = np.array([f.k for f in fits])
    w = np.sqrt(np.array([f.weight for f in fits]))
    base_rss = float(sum(f.rss for f in fits))
    if not np.all(k > 0.0):
        raise ValueError(
            "an unassisted episode moved against the subject's own demonstration "
            "(a negative gain); the recordings do not fit the simulated user model"
        )

    def curve(k0: float, g: float, tau: float) -> np.ndarray:
        return k0 * (1.0 + g * (1.0 - np.exp(-n / tau)))

    g0 = float(np.clip(k.max() / k.min() - 1.0, 0.01, 4.0))
    scale = max(float(k.mean()), 1e-3)
    full = None
    for tau in (10.0, default_episodes, 200.0):
        sol = optimize.least_squares(
            lambda th: w * (curve(*th) - k),
            (float(k.min()), g0, tau),
            bounds=([1e-6, 0.0, 1.0], [np.inf, 5.0, 1000.0]),
            x_scale=[scale, 0.1, 30.0],
        )
        if full is None or sol.cost < full.cost:
            full = sol
    fixed = optimize.least_squares(
        lambda th: w * (curve(th[0], th[1], default_episodes) - k),
        (float(k.min()), g0),
        bounds=([1e-6, 0.0], [np.inf, 5.0]),
        x_scale=[scale, 0.1],
    )
    assert full is not None
    m = len(fits)
    bend_p = 1.0
    if m > 3 and full.cost > 0.0:
        f_stat = max(fixed.cost - full.cost, 0.0) / (full.cost / (m - 3))
        bend_p = float(stats.f.sf(f_stat, 1, m - 3))
    if bend_p < alpha:
        se = _standard_errors(full, 2.0 * float(full.cost) / (m - 3))
        k0, g, tau = (float(v) for v in full.x)
        return PracticeFit(k0, g, tau, True, bend_p, (se[0], se[1], se[2]), base_rss + 2.0 * float(full.cost))
    # the gain's error given the count would understate it: the count is not known
    se = _standard_errors(fixed, 2.0 * float(fixed.cost) / max(m - 2, 1))
    return PracticeFit(
        float(fixed.x[0]),
        float(fixed.x[1]),
        float(default_episodes),
        False,
        bend_p,
        (se[0], None, None),
        base_rss + 2.0 * float(fixed.cost),
    )


@dataclass(frozen=True)
class ComplianceFit:
    """k_s and the stiffening from the episodes with an assistive force."""

    k_s: float
    """Compliance (eq. 15)."""
    stiffening: float
    """Stiffening against force perpendicular to the intended motion (rig/sim.py)."""
    se: tuple[float | None, float | None]
    """Approximate standard errors of k_s and stiffening."""


def _compliance_nls(designs: list[Design], k: np.ndarray) -> ComplianceFit:
    """Nonlinear least squares of v = (K_n drive + k_s L f) / (1 + stiffening c) in (k_s,
    stiffening) over the given episodes' regressors, K_n fixed."""
    free = np.concatenate([kn * d.drive for kn, d in zip(k, designs)])
    push = np.concatenate([d.push for d in designs])
    c = np.concatenate([d.cocontraction for d in designs])[:, None]
    v = np.concatenate([d.velocity for d in designs])

    def residuals(theta: np.ndarray) -> np.ndarray:
        k_s, stiff = theta
        return ((free + k_s * push) / (1.0 + stiff * c) - v).reshape(-1)

    sol = optimize.least_squares(residuals, (5.0, 0.5), bounds=([1e-6, 0.0], [np.inf, np.inf]), x_scale=[1.0, 0.5])
    se = _standard_errors(sol, 2.0 * float(sol.cost) / max(v.size - 2, 1))
    return ComplianceFit(float(sol.x[0]), float(sol.x[1]), (se[0], se[1]))


def compliance(
    assisted: list[Recording], demo_sets: tuple[DemoSet, ...], sim: SimConfig, practice: PracticeFit, *, rounds: int = 6
) -> ComplianceFit | None:
    """k_s and stiffening over every assisted episode, K_n from the practice curve (None without
    any). Which demonstration each episode followed and the two traits are found in turn: a
    first pick (`fit_episode`), the traits for those picks, the picks that fit best with those
    traits, and again, until the picks no longer change (alternating least squares)."""
    if not assisted:
        return None
    k = practice.k(np.array([r.episodes_done for r in assisted]))
    designs = [fit_episode(r, demo_sets[r.demos], sim).design for r in assisted]
    options = [[design(r, d.haptic_mm, sim) for d in demo_sets[r.demos].of_direction(r.direction)] for r in assisted]
    picks: list[int] | None = None
    comp = _compliance_nls(designs, k)
    for _ in range(rounds):
        new = []
        for kn, opts in zip(k, options):
            rss = [
                float(
                    (
                        (
                            (kn * d.drive + comp.k_s * d.push) / (1.0 + comp.stiffening * d.cocontraction[:, None])
                            - d.velocity
                        )
                        ** 2
                    ).sum()
                )
                for d in opts
            ]
            new.append(int(np.argmin(rss)))
        if new == picks:
            break
        picks = new
        designs = [opts[j] for opts, j in zip(options, picks)]
        comp = _compliance_nls(designs, k)
    return comp


def _plateau_lift(s: np.ndarray) -> np.ndarray:
    """The shape of the synthetic demos' lift over the obstacle (rig.demos)."""
    lift = np.clip(1.6 * np.sin(np.pi * s), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * lift)


_S_GRID = np.linspace(0.0, 1.0, 2001)
_U_GRID = _S_GRID - 0.08 * np.sin(2 * np.pi * _S_GRID)  # horizontal progress (rig.demos), monotone


def demo_style(
    demos: DemoSet, *, geometry: TaskGeometry | None = None, duration_scale: float = 1.0
) -> tuple[DemoStyle, dict[str, float | None]]:
    """The demonstration style read off recorded demonstrations, and standard errors. Per
    demonstration: the path parameter s of each sample from the horizontal progress; the lift
    over the straight line between its end points (least squares on the lift shape) and the
    lateral bulge (on sin(pi s)); the tremor amplitude from the height residuals where the lift
    is flat; the speed floor from the samples' s against the speed profile; durations and
    end-point spread as recorded. The way out (+1) gives height and side, the way back (-1) its
    difference from it; durations are divided by `duration_scale` (the protocol's, for simulated
    subjects)."""
    geo = geometry or TaskGeometry()
    lifts: dict[int, list[float]] = {1: [], -1: []}
    sides: dict[int, list[float]] = {1: [], -1: []}
    lengths, tremor_ms, profiles = [], [], []
    ends: dict[tuple[int, int], list[np.ndarray]] = {}
    for d in demos.demos:
        h = d.haptic_mm
        a, b = h[0], h[-1]
        w = np.clip((h[:, 0] - a[0]) / (b[0] - a[0]), 0.0, 1.0)
        s = np.interp(w, _U_GRID, _S_GRID)
        line = a[None, :] + (b - a)[None, :] * w[:, None]
        zr, yr = h[:, 2] - line[:, 2], h[:, 1] - line[:, 1]
        lf, sf = _plateau_lift(s), np.sin(np.pi * s)
        lift = float(lf @ zr / (lf @ lf))
        lifts[d.direction].append(lift)
        sides[d.direction].append(float(sf @ yr / (sf @ sf)))
        k = np.arange(len(h)) / len(h)
        flat = lf >= 1.0 - 1e-9
        if flat.sum() >= 10:
            r = zr[flat] - lift
            tremor_ms.append((float((r**2).mean()), float((np.sin(np.pi * k[flat]) ** 2).mean())))
        lengths.append(len(h) * demos.dt_s)
        profiles.append(s)
        for which, point in ((0, a), (1, b)):
            ends.setdefault((d.direction, which), []).append(point)
    n_out, n_back = len(lifts[1]), len(lifts[-1])
    if n_out < 2 or n_back < 2:
        raise ValueError(
            f"a fit needs at least two recorded demonstrations per direction "
            f"({n_out} out, {n_back} back): record the subject's familiarization "
            "with demos_per_direction >= 2"
        )

    def floor_sse(f: float) -> float:
        return float(sum(((s - speed_profile(len(s), f)) ** 2).sum() for s in profiles))

    floor = float(optimize.minimize_scalar(floor_sse, bounds=(0.0, 1.0), method="bounded").x)
    groups = [np.array(g) for g in (lifts[1], lifts[-1], sides[1], sides[-1])]
    dof = sum(len(g) - 1 for g in groups)
    variability = math.sqrt(sum(float(((g - g.mean()) ** 2).sum()) for g in groups) / dof)
    end_sq = sum(float(((np.array(p) - np.mean(p, axis=0)) ** 2).sum()) for p in ends.values())
    end_dof = sum(3 * (len(p) - 1) for p in ends.values())
    endpoint = math.sqrt(end_sq / end_dof) if end_dof > 0 else DemoStyle().endpoint_sd_mm
    tremor = (
        math.sqrt(2.0 * sum(m for m, _ in tremor_ms) / sum(e for _, e in tremor_ms))
        if tremor_ms
        else DemoStyle().tremor_mm
    )
    sd_len = float(np.std(lengths, ddof=1))
    out_lift, back_lift = float(np.mean(lifts[1])), float(np.mean(lifts[-1]))
    out_side, back_side = float(np.mean(sides[1])), float(np.mean(sides[-1]))
    style = DemoStyle(
        height_mm=out_lift - geo.obstacle_height_mm,
        side_mm=out_side,
        duration_s=float(np.mean(lengths)) / duration_scale,
        duration_sd_s=sd_len / duration_scale,
        speed_floor=floor,
        variability_mm=variability,
        endpoint_sd_mm=endpoint,
        tremor_mm=tremor,
        back_height_mm=back_lift - out_lift,
        back_side_mm=back_side - out_side,
    )
    both = variability * math.sqrt(1.0 / n_out + 1.0 / n_back)
    se: dict[str, float | None] = {
        "style.height_mm": variability / math.sqrt(n_out),
        "style.side_mm": variability / math.sqrt(n_out),
        "style.back_height_mm": both,
        "style.back_side_mm": both,
        "style.duration_s": sd_len / math.sqrt(len(lengths)) / duration_scale,
        "style.duration_sd_s": sd_len / math.sqrt(2.0 * (len(lengths) - 1)) / duration_scale,
        "style.variability_mm": variability / math.sqrt(2.0 * dof),
        "style.endpoint_sd_mm": endpoint / math.sqrt(2.0 * end_dof) if end_dof > 0 else None,
        "style.speed_floor": None,
        "style.tremor_mm": None,
    }
    return style, se


# ---- the fit -------------------------------------------------------------------------------------
def _unfitted_fields() -> list[str]:
    """Trait fields the fit does not estimate (added to the traits after it was written)."""
    names = [f.name for f in fields(SubjectTraits) if f.name not in ("index", "style")]
    names += [f"style.{f.name}" for f in fields(DemoStyle)]
    return [n for n in names if n not in FITTED_TRAITS]


def fit_traits(rec: Recordings, *, index: int = 0) -> tuple[TraitsFit, list[EpisodeFit]]:
    """The traits from the recordings, and the per-episode fits of the unassisted episodes."""
    if len(rec.unassisted) < MIN_UNASSISTED_EPISODES:
        raise ValueError(
            f"{len(rec.unassisted)} unassisted episodes recorded; a fit needs at least {MIN_UNASSISTED_EPISODES}"
        )
    style, se = demo_style(
        DemoSet([d for ds in rec.demo_sets for d in ds.demos], rec.demo_sets[0].dt_s), duration_scale=rec.duration_scale
    )
    free = [fit_episode(r, rec.demo_sets[r.demos], rec.sim) for r in rec.unassisted]
    subject0 = SubjectTraits(index=0, style=DemoStyle())
    practice = practice_curve(free, default_episodes=subject0.practice_episodes)
    steps = sum(f.steps for f in free)
    dof = max(3 * steps - 3, 1)
    tremor = math.sqrt(practice.rss / dof)
    notes: list[str] = []
    comp = compliance(list(rec.assisted), rec.demo_sets, rec.sim, practice)
    if comp is None:
        comp = ComplianceFit(subject0.k_s, subject0.stiffening, (None, None))
        notes.append(
            f"k_s and stiffening not identified: no episode with a recorded assistive "
            f"force; they keep Subject 0's {subject0.k_s:g} and {subject0.stiffening:g}, "
            "and k_u = (k_u k_s) / k_s"
        )
    k_u = practice.k0 / comp.k_s
    se_k0, se_g, se_tau = practice.se
    ku_se = None
    if se_k0 is not None:
        ku_se = k_u * math.sqrt((se_k0 / practice.k0) ** 2 + ((comp.se[0] or 0.0) / comp.k_s) ** 2)
    if not practice.episodes_fitted:
        notes.append(
            f"practice_episodes not identified: the unassisted episodes do not show how "
            f"fast practice builds up (F test of the curve's bend p = {practice.bend_p:.2f}); "
            f"it keeps Subject 0's {practice.episodes:g} and the gain is fitted with it (no "
            "standard error: it depends on the count)"
        )
    elif se_tau is None or se_tau > 0.5 * practice.episodes:
        shown = "n/a" if se_tau is None else f"{se_tau:.0f}"
        notes.append(f"practice_episodes weakly identified (standard error {shown} episodes)")
    unfitted = _unfitted_fields()
    if unfitted:
        notes.append(f"not fitted (Subject 0's values kept): {', '.join(unfitted)}")
    traits = SubjectTraits(
        index=index,
        style=style,
        k_u=k_u,
        k_s=comp.k_s,
        tremor_mm_s=tremor,
        practice_gain=practice.gain,
        practice_episodes=practice.episodes,
        stiffening=comp.stiffening,
    )
    se.update(
        {
            "k_u": ku_se,
            "k_s": comp.se[0],
            "stiffening": comp.se[1],
            "tremor_mm_s": tremor / math.sqrt(2.0 * dof),
            "practice_gain": se_g,
            "practice_episodes": se_tau,
        }
    )
    tss = sum(f.tss for f in free)
    r2 = 1.0 - practice.rss / tss if tss > 0 else 0.0
    return TraitsFit(traits, se, tuple(notes), float(r2), steps), free


def _twin_seed(seed: int, replicate: int, stream: int) -> int:
    """Seeds of the twin's demonstrations (stream 0) and rig (stream 1) in one replicate."""
    return int(np.random.SeedSequence([int(seed), int(replicate), int(stream)]).generate_state(1)[0])


def twin_epoch_times(
    traits: SubjectTraits, rec: Recordings, *, replicates: int = TWIN_REPLICATES, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(recorded, twin) unassisted epoch times: the twin (new demonstrations drawn from its style,
    as a population drawn around it would) runs the recorded unassisted schedule (directions and
    practice counts) `replicates` times."""
    epochs: dict[tuple, list[Recording]] = {}
    for r in rec.unassisted:
        epochs.setdefault(r.epoch, []).append(r)
    full = [eps for eps in epochs.values() if len(eps) == 2]
    recorded = np.array([sum(r.duration_s for r in eps) for eps in full])
    n_per_direction = max(1, min(len(ds.of_direction(d)) for ds in rec.demo_sets for d in (1, -1)))
    twin = []
    for rep in range(replicates):
        subject = SimulatedSubject(
            traits, seed=_twin_seed(seed, rep, 0), sim=rec.sim, duration_scale=rec.duration_scale
        )
        rig = subject.make_rig(subject.demonstrations(n_per_direction), seed=_twin_seed(seed, rep, 1))
        for eps in full:
            total = 0.0
            for r in eps:
                subject.practise(rig, r.episodes_done)
                total += run_episode(rig, r.direction, None, rec.episode).duration_s
            twin.append(total)
    return recorded, np.array(twin)


def twin_check(
    traits: SubjectTraits, rec: Recordings, *, replicates: int = TWIN_REPLICATES, seed: int = 0
) -> TwinCheck:
    """Recorded against twin unassisted epoch times: means, sds and a two-sample KS test."""
    recorded, twin = twin_epoch_times(traits, rec, replicates=replicates, seed=seed)
    if len(recorded) < 2:
        raise ValueError("the twin check needs at least two complete unassisted epochs")
    with warnings.catch_warnings():  # ties: scipy falls back from the exact to the asymptotic p
        warnings.filterwarnings("ignore", "ks_2samp: Exact calculation unsuccessful", RuntimeWarning)
        ks = stats.ks_2samp(recorded, twin)
    return TwinCheck(
        len(recorded),
        len(twin),
        float(recorded.mean()),
        float(recorded.std(ddof=1)),
        float(twin.mean()),
        float(twin.std(ddof=1)),
        float(ks.statistic),
        float(ks.pvalue),
    )


# ---- reading the store ---------------------------------------------------------------------------
def _load_demos(store: Store, ref: DemosRef, code: str) -> DemoSet:
    path = store.data_dir / ref.path
    data = path.read_bytes() if path.exists() else b""
    if sha256_hex(data) != ref.sha256:
        raise RuntimeError(
            f"demonstrations file {path} of {code} is missing or does not match its "
            "recorded sha256; restore it from a backup, then fit again"
        )
    return DemoSet.load(path)


_POSITION = [f"haptic_{a}_mm" for a in "xyz"]
_VELOCITY = [f"haptic_v{a}_mm_s" for a in "xyz"]
_FORCE = [f"force_{a}_n" for a in "xyz"]
"""The samples table's columns the fit reads (docs/data-tables.md)."""


def read_recordings(store: Store, study: str, code: str) -> tuple[Recordings, list[str]]:
    """The subject's recordings from the store (read only) and the demonstration files' paths.
    Unknown study or code, or too few unassisted episodes: ValueError saying what to do."""
    try:
        row = store.get_study(study)
    except NotFoundError:
        known = ", ".join(s["name"] for s in store.list_studies()) or "none"
        raise ValueError(f"no study {study!r} in {store.data_dir} (studies there: {known})") from None
    codes = [s["code"] for s in store.list_subjects(study)]
    if code not in codes:
        raise ValueError(f"no subject {code!r} in study {study!r} (subjects: {', '.join(codes) or 'none'})")
    protocol: Protocol = parse_protocol(row["protocol_toml"], f"study {study!r} protocol")
    eps = episodes_table(store, study)
    eps = eps[eps["subject"] == code]
    ok = eps[eps["outcome"] != "failed"].copy()
    ok["episodes_done"] = ok.groupby("session").cumcount()  # the engine's count: non-failed only
    free = ok[(ok["condition"] == UNASSISTED) & (ok["mean_force"] == 0.0)]
    sessions = {s["number"]: s for s in store.list_sessions(code, study=study)}
    if len(free) < MIN_UNASSISTED_EPISODES:
        if not sessions or any(s["status"] in ("running", "paused") for s in sessions.values()):
            todo = (
                f"their {'session has not started' if not sessions else 'session is not finished'}: "
                "run it to its end (tahsc study resume, or the app), then fit again"
            )
        else:
            todo = (
                "their protocol records no more (Subject 0, who trains policy-zero, has only "
                "the familiarization's): fit a subject who ran the no-assistance test blocks, "
                "or run a protocol with more unassisted epochs"
            )
        raise ValueError(
            f"subject {code} of study {study!r} has {len(free)} unassisted episodes (familiarization "
            f"and the no-assistance test blocks); a fit needs at least {MIN_UNASSISTED_EPISODES}: "
            f"{todo}"
        )
    pushed = ok[ok["mean_force"] > 0.0]
    demo_sets: list[DemoSet] = []
    paths: list[str] = []
    set_of: dict[int, int] = {}
    states: dict[int, EngineState | None] = {}
    for number in sorted(set(free["session"]) | set(pushed["session"])):
        sid = sessions[number]["id"]
        states[number] = state = EngineState.read_stored(store.get_engine_state(sid), f"session {sid} of {code}")
        ref = None if state is None else state.demos
        if ref is None:
            raise ValueError(
                f"session {number} of {code} recorded no demonstrations; a fit needs "
                "the familiarization's demonstrations"
            )
        set_of[number] = len(demo_sets)
        demo_sets.append(_load_demos(store, ref, code))
        paths.append(ref.path)
    first = states[int(free["session"].iloc[0])]
    simulated = first is not None and bool(first.participant.get("simulated"))
    samples = samples_table(store, list(free["episode_id"]) + list(pushed["episode_id"]))
    by_id = {eid: g for eid, g in samples.groupby("episode_id")}

    def recording(r: pd.Series) -> Recording:
        g = by_id[int(r["episode_id"])]
        return Recording(
            int(r["episode_id"]),
            int(r["direction"]),
            int(r["episodes_done"]),
            set_of[int(r["session"])],
            g[_POSITION].to_numpy(dtype=np.float64),
            g[_VELOCITY].to_numpy(dtype=np.float64),
            g[_FORCE].to_numpy(dtype=np.float64),
            float(r["duration_s"]),
            (int(r["session"]), str(r["stage"]), int(r["block"]), int(r["epoch"])),
        )

    rec = Recordings(
        tuple(demo_sets),
        tuple(recording(r) for _, r in free.iterrows()),
        tuple(recording(r) for _, r in pushed.iterrows()),
        protocol.sim_config(),
        protocol.train_config().episode,
        protocol.simulation.duration_scale if simulated else 1.0,
    )
    return rec, paths


def fit_subject(
    data_dir: str | Path,
    study: str,
    code: str,
    *,
    seed: int = 0,
    replicates: int = TWIN_REPLICATES,
    now: datetime | None = None,
    db_url: str | None = None,
) -> SubjectFit:
    """Fit subject `code` of `study` in the store at `data_dir` (its rows in the database
    `db_url`, default the SQLite file there; read only, nothing is written)."""
    with open_store(data_dir, db_url, read_only=True) as store:  # missing: refused, nothing created
        rec, paths = read_recordings(store, study, code)
    fitted, _ = fit_traits(rec, index=subject_index(code))
    check = twin_check(fitted.traits, rec, replicates=replicates, seed=seed)
    return SubjectFit(
        study=study,
        subject=code,
        traits=fitted.traits,
        standard_errors=fitted.standard_errors,
        notes=fitted.notes,
        velocity_r2=fitted.velocity_r2,
        residual_sd_mm_s=fitted.traits.tremor_mm_s,
        steps=fitted.steps,
        unassisted_episodes=tuple(r.episode_id for r in rec.unassisted),
        assisted_episodes=tuple(r.episode_id for r in rec.assisted),
        demos=tuple(paths),
        twin=check,
        code_version=code_version(),
        fitted_at=(now or datetime.now(UTC)).isoformat(),
    )


def fit_path(data_dir: str | Path, study: str, code: str) -> Path:
    return Path(data_dir) / FITS_DIR / study / f"{code}.json"


def save_fit(fit: SubjectFit, data_dir: str | Path) -> Path:
    """Write the fit atomically to <data_dir>/fits/<study>/<code>.json; returns the path."""
    path = fit_path(data_dir, fit.study, fit.subject)
    atomic_write(path, fit.to_json().encode("utf-8"))
    return path


def load_fit(path: str | Path) -> SubjectFit:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such fit file") from None
    return SubjectFit.from_json(text, str(path))


def load_fitted(directory: str | Path) -> tuple[SubjectTraits, ...]:
    """The fitted traits stored under `directory` (a data dir, its fits/ folder, or one study's
    folder in it), in path order: what `--population-from DIR` draws a population around."""
    root = Path(directory)
    if not root.is_dir():
        raise FileNotFoundError(
            f"{root}: no such directory of fitted subjects; fit subjects with "
            "`tahsc subject fit --data DIR --study S --code C` first"
        )
    base = root / FITS_DIR if (root / FITS_DIR).is_dir() else root
    files = sorted(p for p in base.rglob("*.json") if not p.name.startswith("."))
    fits = []
    for p in files:
        try:
            if json.loads(p.read_text(encoding="utf-8")).get("format") != FIT_FORMAT:
                continue
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            continue
        fits.append(load_fit(p).traits)
    if not fits:
        raise FileNotFoundError(
            f"{root} holds no fitted subjects (fits/<study>/<code>.json); fit "
            "subjects with `tahsc subject fit --data DIR --study S --code C` first"
        )
    return tuple(fits)


# ---- parameter recovery --------------------------------------------------------------------------
def simulate_recordings(
    traits: SubjectTraits, protocol: Protocol, *, seed: int = 0, simulate_training: bool = False
) -> Recordings:
    """What a study of `protocol` would record of a simulated subject with these traits, without
    a store: their demonstrations, then the subject's plan slot by slot (protocol.plan, with its
    counterbalancing). Unassisted slots run unassisted; the test slots with a policy run under
    random AR-p forces (sigma = the protocol's exploration scale), a known input standing in for
    the policy. Training slots only count as practice unless `simulate_training`."""
    config = protocol.train_config()
    sim = protocol.sim_config()
    subject = SimulatedSubject(
        traits, seed=_twin_seed(seed, traits.index, 2), sim=sim, duration_scale=protocol.simulation.duration_scale
    )
    demos = subject.demonstrations(protocol.familiarization.demos_per_direction)
    rig = subject.make_rig(demos, seed=_twin_seed(seed, traits.index, 3))
    noise = ARProcess(config.ar_order, config.ar_alpha, 3, seed=_twin_seed(seed, traits.index, 4))
    plan = subject_plan(protocol, ROLE_SUBJECT, traits.index, seed)
    free: list[Recording] = []
    pushed: list[Recording] = []
    done = 0
    for slot in plan_slots(plan):
        if slot.train_block and not simulate_training:
            done += 1
            continue
        subject.practise(rig, done)
        assisted = slot.condition != UNASSISTED
        r = run_episode(
            rig,
            slot.direction,
            (lambda o: np.zeros(3)) if assisted else None,
            config.episode,
            noise=noise if assisted else None,
        )
        if r.outcome != "failed":
            s = r.samples
            rec = Recording(
                0,
                slot.direction,
                done,
                0,
                s[:, Samples.HAPTIC_POS].copy(),
                s[:, Samples.HAPTIC_VEL].copy(),
                s[:, Samples.FORCE].copy(),
                r.duration_s,
                (1, slot.stage, slot.block, slot.epoch),
            )
            (pushed if assisted else free).append(rec)
            done += 1
    return Recordings((demos,), tuple(free), tuple(pushed), sim, config.episode, protocol.simulation.duration_scale)


def _trait_values(traits: SubjectTraits) -> dict[str, float]:
    d = traits.to_dict()
    out = {k: float(d[k]) for k in FITTED_TRAITS if not k.startswith("style.")}
    out.update({k: float(d["style"][k.split(".", 1)[1]]) for k in FITTED_TRAITS if k.startswith("style.")})
    return out


@dataclass(frozen=True)
class Recovery:
    """A parameter-recovery run: known traits against fitted ones, and the twin checks."""

    traits: pd.DataFrame
    """One row per subject and trait: subject, trait, true, fitted, se, abs_error, rel_error."""
    twin: pd.DataFrame
    """One row per subject: the twin check's fields (TwinCheck) and the fit's velocity_r2."""
    wall_s: float
    """Wall time of the whole run, s."""


def recover(
    traits: SubjectTraits, protocol: Protocol, *, seed: int = 0, replicates: int = TWIN_REPLICATES
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Simulate one subject's recordings, fit them, compare: (one row per trait, the twin row)."""
    rec = simulate_recordings(traits, protocol, seed=seed)
    fitted, _ = fit_traits(rec, index=traits.index)
    check = twin_check(fitted.traits, rec, replicates=replicates, seed=seed)
    true, got = _trait_values(traits), _trait_values(fitted.traits)
    code = f"S{traits.index:02d}"
    rows = []
    for trait in FITTED_TRAITS:
        err = abs(got[trait] - true[trait])
        rows.append(
            {
                "subject": code,
                "trait": trait,
                "true": true[trait],
                "fitted": got[trait],
                "se": fitted.standard_errors.get(trait),
                "abs_error": err,
                "rel_error": err / abs(true[trait]) if true[trait] != 0 else float("nan"),
            }
        )
    return rows, {
        "subject": code,
        **asdict(check),
        "velocity_r2": fitted.velocity_r2,
        "unassisted_episodes": len(rec.unassisted),
        "assisted_episodes": len(rec.assisted),
    }


def recovery(
    out_dir: str | Path | None,
    n_subjects: int = 12,
    *,
    protocol: Protocol | None = None,
    seed: int = 0,
    replicates: int = TWIN_REPLICATES,
    quiet: bool = True,
) -> Recovery:
    """Parameter recovery: subjects 1..n of the population with study seed `seed` run the
    protocol's plan (default the shipped paper protocol) in simulation, are fitted and compared
    with their known traits. Writes recovery.csv, recovery_summary.csv and twin.csv to `out_dir`
    (None: nothing written)."""
    if n_subjects < 1:
        raise ValueError(f"the number of subjects must be >= 1, got {n_subjects}")
    protocol = protocol or load_protocol(shipped_protocol("paper"))
    t0 = time.monotonic()
    population = Population(seed=seed)
    rows, twins = [], []
    for i in range(1, n_subjects + 1):
        r, t = recover(population.traits(i), protocol, seed=seed, replicates=replicates)
        rows += r
        twins.append(t)
        if not quiet:
            print(f"{t['subject']}: fitted; twin check KS p = {t['ks_p']:.2f}", file=sys.stderr)
    result = Recovery(pd.DataFrame(rows), pd.DataFrame(twins), time.monotonic() - t0)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        result.traits.to_csv(out / "recovery.csv", index=False)
        recovery_summary(result).to_csv(out / "recovery_summary.csv", index=False)
        result.twin.to_csv(out / "twin.csv", index=False)
    return result


def recovery_summary(result: Recovery) -> pd.DataFrame:
    """Per trait: subjects, median relative error, median absolute error, the worst relative
    error and the median true value."""
    g = result.traits.groupby("trait", sort=False)
    return pd.DataFrame(
        {
            "subjects": g["subject"].count(),
            "median_rel_error": g["rel_error"].median(),
            "median_abs_error": g["abs_error"].median(),
            "max_rel_error": g["rel_error"].max(),
            "median_true": g["true"].median(),
        }
    ).reset_index()


def main(argv: list[str] | None = None) -> int:
    """`python -m protocol.fit recovery [--subjects 12] [--seed 0] [--out DIR]`."""
    p = argparse.ArgumentParser(
        prog="python -m protocol.fit", description="Parameter recovery of the subject fit (docs/fit.md)."
    )
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("recovery", help="simulate subjects with known traits, fit them, compare")
    r.add_argument("--subjects", type=int, default=12, help="simulated subjects (default 12)")
    r.add_argument("--seed", type=int, default=0, help="study seed: which subjects are drawn (default 0)")
    r.add_argument(
        "--replicates",
        type=int,
        default=TWIN_REPLICATES,
        help=f"twin check: times the twin runs the recorded schedule (default {TWIN_REPLICATES})",
    )
    r.add_argument(
        "--protocol",
        default="paper",
        help="protocol whose plan the subjects run: a shipped name (default paper) or a file",
    )
    r.add_argument("--out", default="runs/fit-recovery", help="output directory (default runs/fit-recovery)")
    args = p.parse_args(argv)
    try:
        path = Path(args.protocol)
        protocol = load_protocol(path if path.suffix == ".toml" else shipped_protocol(args.protocol))
        res = recovery(
            args.out, args.subjects, protocol=protocol, seed=args.seed, replicates=args.replicates, quiet=False
        )
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"python -m protocol.fit: error: {e}", file=sys.stderr)
        return 2
    summary = recovery_summary(res)
    print("| trait | subjects | median relative error | median absolute error | median true value |")
    print("|---|---|---|---|---|")
    for _, row in summary.iterrows():
        print(
            f"| {row['trait']} | {row['subjects']} | {row['median_rel_error']:.1%} | "
            f"{row['median_abs_error']:.3g} | {row['median_true']:.3g} |"
        )
    tw = res.twin
    print(
        f"twin check: KS p > 0.05 for {int((tw['ks_p'] > 0.05).sum())} of {len(tw)} subjects; "
        f"recorded {tw['recorded_mean_s'].mean():.2f} s against twin {tw['twin_mean_s'].mean():.2f} s "
        f"mean unassisted epoch time; wall time {res.wall_s:.0f} s"
    )
    print(f"wrote {args.out}/recovery.csv, recovery_summary.csv, twin.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
