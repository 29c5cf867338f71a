"""The personalization ceiling: before any training, how much could a personal policy gain at most
over a policy fitted to Subject 0? (docs/population.md, "The ceiling")

For each simulated subject of a protocol's population, the epoch time (one episode per direction)
under three assistances, driven through the real episode loop (`controller.episode.run_episode`)
with the protocol's episode settings, so the times compare with a study's:

- `none`: no assistance;
- `subject0_field`: an ideal field along Subject 0's path, a force of magnitude f_max along the
  tangent of Subject 0's mean demonstrated path of that direction (at the path point nearest the
  haptic tip): the best a policy fitted to Subject 0 could do for this subject;
- `own_field`: the same field along the subject's own mean demonstrated path.

The fields are functions of the haptic position and the direction only, as a policy's are (a
policy sees the positions and the task code, not which demonstration the user follows this
episode). Every assistance runs the same episodes: the same rig seed, so the same demonstration
draws and tremor noise (common random numbers), and the subject's vigour at the start of the
post-test (the practice effect after the episodes before it).

    table = ceiling_table(shipped_protocol("quick"), n_subjects=8, spread=1.0)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from tahsc.controller.episode import EpisodeConfig, Policy, run_episode
from tahsc.protocol.schema import Protocol, load_protocol
from tahsc.protocol.seeds import derive_seed
from tahsc.rig.demos import DemoSet
from tahsc.rig.simulated_subject import DEFAULT_SPREAD, Population, SimulatedSubject, SubjectTraits

if TYPE_CHECKING:
    from matplotlib.figure import Figure

CEILING_COLUMNS = ("subject", "spread", "none_s", "subject0_field_s", "own_field_s", "personal_gain_s")
"""ceiling.csv: one row per subject; times are mean epoch times (s, both directions);
personal_gain_s = subject0_field_s - own_field_s (> 0: the subject's own path assists better)."""
ASSISTANCES = ("none", "subject0_field", "own_field")
DEFAULT_EPOCHS = 10
"""Epochs per assistance and subject (each epoch: one episode per direction)."""
PATH_SAMPLES = 200
"""Points of a mean path (demos resampled by normalised arc length)."""


@dataclass(frozen=True)
class PathField:
    """A force field of magnitude 1 (action units) along a path, per direction."""

    paths: dict[int, np.ndarray]
    """Direction (+1 / -1) -> (PATH_SAMPLES, 3) mean haptic path, mm."""

    @classmethod
    def from_demos(cls, demos: DemoSet) -> PathField:
        return cls({d: mean_path(demos, d) for d in (1, -1)})

    def action(self, direction: int, haptic_mm: np.ndarray) -> np.ndarray:
        """Unit tangent of the direction's path at the point nearest `haptic_mm`."""
        path = self.paths[direction]
        i = int(np.argmin(np.sum((path - haptic_mm) ** 2, axis=1)))
        j = min(i + 1, len(path) - 1)
        t = path[j] - path[j - 1]
        n = float(np.linalg.norm(t))
        return t / n if n > 0 else np.zeros(3)

    def policy(self, direction: int, omega_mm: float) -> Policy:
        """The field as an episode policy: observation -> action (the haptic tip is obs[3:6])."""
        return lambda obs: self.action(direction, np.asarray(obs[3:6]) * omega_mm)


def mean_path(demos: DemoSet, direction: int, n: int = PATH_SAMPLES) -> np.ndarray:
    """The mean of a direction's demonstrations, each resampled at `n` points evenly spaced in
    arc length (so demos of different durations and speed profiles average point by point)."""
    ds = demos.of_direction(direction)
    if not ds:
        raise ValueError(f"the demonstrations have none in direction {direction:+d}")
    out = []
    u = np.linspace(0.0, 1.0, n)
    for d in ds:
        p = d.haptic_mm
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        s = s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, len(p))
        out.append(np.stack([np.interp(u, s, p[:, k]) for k in range(3)], axis=1))
    return np.mean(out, axis=0)


def population_subject(protocol: Protocol, population: Population, index: int) -> SimulatedSubject:
    """Subject `index` built as a simulated study builds them (protocol.study.simulated_subject),
    from `population`."""
    return SimulatedSubject(
        population.traits(index),
        seed=derive_seed(population.seed, index, "demos"),
        sim=protocol.sim_config(),
        duration_scale=protocol.simulation.duration_scale,
    )


def episodes_before_post(protocol: Protocol) -> int:
    """Episodes a subject has done when the post-test starts (familiarization's epochs and every
    stage before post, two episodes an epoch; a training epoch's testing epoch counts too)."""
    n = 2 * protocol.familiarization.epochs
    for stage in protocol.stages:
        if stage.name == "post":
            break
        for b in stage.blocks:
            tests = b.epochs // b.test_every if b.train and b.test_every else 0
            n += 2 * (b.epochs + tests)
    return n


def epoch_times(
    subject: SimulatedSubject,
    demos: DemoSet,
    field: PathField | None,
    *,
    episode: EpisodeConfig,
    rig_seed: int,
    epochs: int,
    episodes_done: int,
) -> np.ndarray:
    """Epoch times (s) of `subject` under `field` (None: no assistance), `epochs` epochs."""
    rig = subject.make_rig(demos, seed=rig_seed)
    subject.practise(rig, episodes_done)
    times = np.zeros(epochs)
    for e in range(epochs):
        for direction in (1, -1):
            policy = None if field is None else field.policy(direction, episode.omega_mm)
            r = run_episode(rig, direction, policy, episode)
            times[e] += r.duration_s
    return times


def ceiling_table(
    protocol: Protocol | str | Path,
    n_subjects: int,
    spread: float | None = None,
    *,
    seed: int = 0,
    epochs: int = DEFAULT_EPOCHS,
    around: tuple[SubjectTraits, ...] = (),
    progress: Callable[[int, int], None] | None = None,
) -> pd.DataFrame:
    """The ceiling of subjects 1..n_subjects of the population `Population(seed, spread, around)`
    (spread None = the protocol's `[simulation] spread`): one row per subject, columns
    CEILING_COLUMNS. progress(subjects done, subjects) after each subject."""
    if not isinstance(protocol, Protocol):
        protocol = load_protocol(protocol)
    if isinstance(n_subjects, bool) or not isinstance(n_subjects, (int, np.integer)) or n_subjects < 1:
        raise ValueError(f"the ceiling needs at least 1 subject, got {n_subjects!r}")
    if isinstance(epochs, bool) or not isinstance(epochs, (int, np.integer)) or epochs < 1:
        raise ValueError(f"the ceiling needs at least 1 epoch per assistance, got {epochs!r}")
    if spread is None:  # the protocol's [simulation] spread, as protocol.study.protocol_spread
        spread = DEFAULT_SPREAD if protocol.simulation.spread is None else protocol.simulation.spread
    population = Population(seed=int(seed), spread=spread, around=tuple(around))
    episode = protocol.train_config().episode
    n_demos = protocol.familiarization.demos_per_direction
    done = episodes_before_post(protocol)
    zero = population_subject(protocol, population, 0)
    subject0_field = PathField.from_demos(zero.demonstrations(n_demos))
    rows = []
    for index in range(1, int(n_subjects) + 1):
        subject = population_subject(protocol, population, index)
        demos = subject.demonstrations(n_demos)
        fields_ = {"none": None, "subject0_field": subject0_field, "own_field": PathField.from_demos(demos)}
        rig_seed = derive_seed(population.seed, index, "rig")
        mean = {
            name: float(
                epoch_times(
                    subject, demos, f, episode=episode, rig_seed=rig_seed, epochs=int(epochs), episodes_done=done
                ).mean()
            )
            for name, f in fields_.items()
        }
        rows.append(
            {
                "subject": f"S{index:02d}",
                "spread": population.spread,
                "none_s": mean["none"],
                "subject0_field_s": mean["subject0_field"],
                "own_field_s": mean["own_field"],
                "personal_gain_s": mean["subject0_field"] - mean["own_field"],
            }
        )
        if progress is not None:
            progress(index, int(n_subjects))
    return pd.DataFrame(rows, columns=list(CEILING_COLUMNS))


def ceiling_figure(table: pd.DataFrame) -> Figure:
    """Per subject, the mean epoch time with no assistance, Subject 0's field and their own
    field (bars), and the personal gain (subject0_field_s - own_field_s) written above each
    subject. A matplotlib Figure, built without pyplot."""
    from matplotlib.figure import Figure  # deferred: start-up time

    fig = Figure(figsize=(max(5.0, 0.9 * len(table) + 2.0), 3.8), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(table))
    width = 0.27
    labels = {
        "none_s": "no assistance",
        "subject0_field_s": "field along Subject 0's path",
        "own_field_s": "field along their own path",
    }
    colours = {"none_s": "0.7", "subject0_field_s": "tab:orange", "own_field_s": "tab:blue"}
    for k, col in enumerate(labels):
        ax.bar(x + (k - 1) * width, table[col], width, label=labels[col], color=colours[col])
    top = float(table[list(labels)].to_numpy().max()) if len(table) else 1.0
    for xi, gain in zip(x, table["personal_gain_s"]):
        ax.text(float(xi), top * 1.03, f"{gain:+.2f}", ha="center", va="bottom", fontsize=8)
    ax.set_ylim(0, top * 1.18)
    ax.set_xticks(x, table["subject"])
    ax.set_ylabel("mean epoch time (s)")
    spreads = sorted(set(float(v) for v in table["spread"]))
    ax.set_title(
        f"Personalization ceiling (spread {', '.join(f'{v:g}' for v in spreads)}; numbers: personal gain, s per epoch)",
        fontsize=9,
    )
    ax.legend(fontsize=8, loc="lower right")
    return fig


def write_ceiling(table: pd.DataFrame, out: str | Path) -> tuple[Path, Path]:
    """DIR/ceiling.csv and DIR/ceiling.png; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv, png = out / "ceiling.csv", out / "ceiling.png"
    table.to_csv(csv, index=False, columns=list(CEILING_COLUMNS))
    ceiling_figure(table).savefig(png, dpi=120)
    return csv, png


__all__ = [
    "ASSISTANCES",
    "CEILING_COLUMNS",
    "DEFAULT_EPOCHS",
    "PathField",
    "ceiling_figure",
    "ceiling_table",
    "epoch_times",
    "episodes_before_post",
    "mean_path",
    "population_subject",
    "write_ceiling",
]
