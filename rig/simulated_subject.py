"""Simulated subjects: the paper's simulated user (rig.sim) with personal traits, so a whole study
can be run in silico before anyone is booked.

Traits (`SubjectTraits`), drawn from the subject index and a population seed; none of them
encodes an outcome (nothing depends on the condition or the stage):

- demonstration style (`rig.demos.DemoStyle`): clearance over the obstacle (`height_mm`), the
  route around it (`side_mm`: left or right, 12-40 mm out), a different way back
  (`back_side_mm`, `back_height_mm`), how long a demonstration takes (`duration_s`: their pace),
  how much the speed drops at the ends (`speed_floor`: braking at the platforms), between-demo
  spread (`variability_mm`) and smooth tremor (`tremor_mm`);
- vigour `k_u`: the user's force per length unit of distance to the demo target (eq. 14);
- compliance `k_s`: the user's velocity per unit of total force, own + assistive (eq. 15);
- stiffening: how much they co-contract against a force perpendicular to their intended motion
  (`rig.sim.SimConfig.stiffening`): a push off their own path slows them, a push along it does not;
- tremor `tremor_mm_s`: white velocity noise (standard deviation, mm/s);
- practice: vigour grows with the number of episodes performed,
  `k_u(n) = k_u * (1 + practice_gain * (1 - exp(-n / practice_episodes)))`, a function of the
  episodes done only, whatever their condition (the paper saw unassisted time drop from pre to
  post: the subjects learn the task).

Subject 0 is the paper's simulated user (the default DemoStyle, k_u = k_s = 5, no velocity tremor,
no stiffening) with the default practice effect; subjects 1, 2, ... of a `Population` draw their
traits from `numpy.random.default_rng([population_seed, index])` within the ranges documented on
`SubjectTraits.draw`, every difference from Subject 0 scaled by the population's `spread`
(0 = Subject 0's twins, `DEFAULT_SPREAD` = 1 = the documented ranges). Why these traits and these
ranges, and what a simulated person cannot show: docs/population.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from tahsc.rig.demos import DemoSet, DemoStyle, generate_demos
from tahsc.rig.interface import Camera
from tahsc.rig.sim import SimConfig, SimRig

DEFAULT_SPREAD = 1.0
"""The documented population: every between-subject difference at the ranges on `SubjectTraits.draw`."""


def _check_spread(spread: float) -> float:
    try:
        value = float(spread)
    except (TypeError, ValueError):
        raise ValueError(f"the population spread must be a number >= 0, got {spread!r}") from None
    if not np.isfinite(value) or value < 0.0:
        raise ValueError(
            f"the population spread must be a number >= 0 (0 = every subject is "
            f"Subject 0's twin, {DEFAULT_SPREAD:g} = the documented population), got {spread!r}"
        )
    return value


def _scale(kind: str, centre: float, raw: float, origin: float, spread: float) -> float:
    """A trait `spread` times as far from `centre` as the raw draw `raw` is from Subject 0's
    value `origin`: additive (`add`), or on a log scale for positive traits (`mul`)."""
    if spread == 1.0 and centre == origin:
        return float(raw)  # the documented population exactly as drawn
    if kind == "mul":
        return float(centre * (raw / origin) ** spread)
    return float(centre + spread * (raw - origin))


@dataclass(frozen=True)
class SubjectTraits:
    """One simulated person."""

    index: int
    """Subject index (S00 -> 0)."""
    style: DemoStyle
    """How they demonstrate (path height, side, duration, ...)."""
    k_u: float = 5.0
    """Vigour: user force per simulator length unit of distance to the target (eq. 14)."""
    k_s: float = 5.0
    """Compliance: velocity (length units/s) per force unit, own + assistive (eq. 15)."""
    tremor_mm_s: float = 0.0
    """Velocity tremor, standard deviation, mm/s."""
    practice_gain: float = 0.10
    """Relative growth of k_u after many episodes (0.10 = 10 % more vigour)."""
    practice_episodes: float = 60.0
    """Episodes over which the practice effect builds up (e-folding count)."""
    stiffening: float = 0.0
    """How much they stiffen against a force perpendicular to their intended motion: their
    admittance k_s is divided by 1 + stiffening * (that force, force units, low-passed); 0 = the
    paper's user, who lets any push add to their motion (rig.sim.SimConfig.stiffening)."""

    @classmethod
    def draw(
        cls, index: int, population_seed: int = 0, spread: float = DEFAULT_SPREAD, around: SubjectTraits | None = None
    ) -> SubjectTraits:
        """The traits of subject `index`. Index 0 is the paper's simulated user; others draw
        (at spread 1) from `numpy.random.default_rng([population_seed, index])`:

        height_mm U(-10, 20), side_mm U(-20, 20), duration_s U(5.0, 8.5), speed_floor
        U(0.2, 0.5), variability_mm U(1.5, 4.5), tremor_mm U(0.1, 0.5); k_u and k_s
        5 * exp(N(0, 0.15)) clipped to [3.5, 7]; tremor_mm_s U(0, 15); practice_gain
        U(0.05, 0.20); practice_episodes U(30, 90); and the traits that make the best
        assistance differ between people (docs/population.md): the route, side_mm =
        sign(u) * (12 + 28 |u|) mm, u ~ U(-1, 1) (around the obstacle on the left or the right,
        12-40 mm out), a different way back, back_side_mm U(-30, 30) and back_height_mm
        U(-10, 10), and stiffening U(0.5, 2.0) against perpendicular force.

        `spread` (>= 0) scales every difference from Subject 0: a trait is Subject 0's value plus
        `spread` times the drawn difference (positive scale traits -- durations, gains, counts --
        on a log scale: Subject 0's value times the drawn ratio to the power `spread`). spread = 0
        gives Subject 0's twin, 1 the ranges above. With `around` (e.g. a fitted subject), the same
        differences are applied around `around`'s traits instead of Subject 0's (index 0 then gives
        `around` itself, renumbered 0). Index 0 with around=None is the paper's user whatever the
        spread.
        """
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise ValueError(f"subject index must be an integer >= 0, got {index!r}")
        spread = _check_spread(spread)
        index = int(index)
        if around is None and index == 0:
            return cls(index=0, style=DemoStyle())
        centre = around if around is not None else cls(index=0, style=DemoStyle())
        if index == 0:
            return replace(centre, index=0)
        origin = cls(index=0, style=DemoStyle())
        raw_style, raw = _raw_draw(index, population_seed)
        style = {
            name: _scale(kind, getattr(centre.style, name), raw_style[name], getattr(origin.style, name), spread)
            for name, kind in _STYLE_KINDS.items()
        }
        style = _clip(style, _STYLE_BOUNDS)
        traits = {
            name: _scale(kind, getattr(centre, name), raw[name], getattr(origin, name), spread)
            for name, kind in _TRAIT_KINDS.items()
        }
        traits = _clip(traits, _TRAIT_BOUNDS)
        return cls(index=index, style=replace(centre.style, **style), **traits)

    def k_u_after(self, episodes_done: int) -> float:
        """Vigour after `episodes_done` episodes (the practice effect)."""
        n = max(int(episodes_done), 0)
        return self.k_u * (1.0 + self.practice_gain * (1.0 - np.exp(-n / self.practice_episodes)))

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready (the style as a nested table)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SubjectTraits:
        """The traits `to_dict` wrote. Unknown or non-numeric fields are refused, naming them;
        fields left out take their defaults (Subject 0's)."""
        if not isinstance(d, dict):
            raise ValueError(f"simulated subject traits must be a table of fields, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(
                f"unknown simulated subject trait(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})"
            )
        style_d = d.get("style", {})
        if isinstance(style_d, DemoStyle):
            style = style_d
        else:
            if not isinstance(style_d, dict):
                raise ValueError("the trait 'style' must be a table of demonstration style fields")
            style_known = {f.name for f in fields(DemoStyle)}
            bad = sorted(set(style_d) - style_known)
            if bad:
                raise ValueError(
                    f"unknown demonstration style field(s) {', '.join(bad)} (known: {', '.join(sorted(style_known))})"
                )
            style = DemoStyle(**{k: _number(f"style.{k}", v) for k, v in style_d.items()})
        values = {k: _number(k, v) for k, v in d.items() if k not in ("style", "index")}
        index = d.get("index", 0)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise ValueError(f"the trait 'index' must be an integer >= 0, got {index!r}")
        return cls(index=int(index), style=style, **values)


def _number(name: str, value: Any) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not np.isfinite(value)
    ):
        raise ValueError(f"the simulated subject trait '{name}' must be a finite number, got {value!r}")
    return float(value)


_STYLE_KINDS = {
    "height_mm": "add",
    "side_mm": "add",
    "duration_s": "mul",
    "speed_floor": "add",
    "variability_mm": "mul",
    "tremor_mm": "mul",
    "back_side_mm": "add",
    "back_height_mm": "add",
}
"""How each drawn DemoStyle field scales with the spread (`_scale`)."""
_TRAIT_KINDS = {
    "k_u": "mul",
    "k_s": "mul",
    "tremor_mm_s": "add",
    "practice_gain": "add",
    "practice_episodes": "mul",
    "stiffening": "add",
}
"""How each drawn SubjectTraits field scales with the spread (`_scale`)."""
_STYLE_BOUNDS: dict[str, tuple[float | None, float | None]] = {"speed_floor": (0.05, 0.95)}
"""Physical limits a large spread must not cross (a speed floor is a fraction of the mean speed)."""
_TRAIT_BOUNDS: dict[str, tuple[float | None, float | None]] = {
    "tremor_mm_s": (0.0, None),
    "practice_gain": (0.0, None),
    "stiffening": (0.0, None),
}
"""Physical limits a large spread must not cross (noise and practice are not negative)."""


def _clip(values: dict[str, float], bounds: dict[str, tuple[float | None, float | None]]) -> dict[str, float]:
    out = dict(values)
    for name, (lo, hi) in bounds.items():
        if name in out:
            out[name] = float(np.clip(out[name], -np.inf if lo is None else lo, np.inf if hi is None else hi))
    return out


def _raw_draw(index: int, population_seed: int) -> tuple[dict[str, float], dict[str, float]]:
    """Subject `index`'s differences at spread 1: (DemoStyle fields, SubjectTraits fields)."""
    rng = np.random.default_rng([int(population_seed), int(index)])
    side = float(rng.uniform(-1.0, 1.0))  # the route: left or right of the obstacle, 12-40 mm out
    style = {
        "height_mm": float(rng.uniform(-10.0, 20.0)),
        "side_mm": float(np.sign(side) * (12.0 + 28.0 * abs(side))),
        "duration_s": float(rng.uniform(5.0, 8.5)),
        "speed_floor": float(rng.uniform(0.2, 0.5)),
        "variability_mm": float(rng.uniform(1.5, 4.5)),
        "tremor_mm": float(rng.uniform(0.1, 0.5)),
    }

    def gain() -> float:
        return float(np.clip(5.0 * np.exp(rng.normal(0.0, 0.15)), 3.5, 7.0))

    traits = {
        "k_u": gain(),
        "k_s": gain(),
        "tremor_mm_s": float(rng.uniform(0.0, 15.0)),
        "practice_gain": float(rng.uniform(0.05, 0.20)),
        "practice_episodes": float(rng.uniform(30.0, 90.0)),
    }
    # drawn after the traits above, which keep the values they had before these existed
    style["back_side_mm"] = float(rng.uniform(-30.0, 30.0))
    style["back_height_mm"] = float(rng.uniform(-10.0, 10.0))
    traits["stiffening"] = float(rng.uniform(0.5, 2.0))
    return style, traits


@dataclass(frozen=True)
class Population:
    """A simulated population: who subject i is, for every i."""

    seed: int = 0
    """Population seed (a simulated study's seed): subject i's draws come from [seed, i]."""
    spread: float = DEFAULT_SPREAD
    """Scales every between-subject difference: 0 = everyone is Subject 0's (or their centre's)
    twin, the null control; 1 = the documented ranges (`SubjectTraits.draw`)."""
    around: tuple[SubjectTraits, ...] = ()
    """Centres to draw around (e.g. fitted subjects): subject i >= 1 draws around
    around[(i - 1) % len(around)]; empty = around Subject 0."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "spread", _check_spread(self.spread))
        object.__setattr__(self, "around", tuple(self.around))
        for t in self.around:
            if not isinstance(t, SubjectTraits):
                raise ValueError(f"a population is drawn around simulated subject traits, got {type(t).__name__}")

    def traits(self, index: int) -> SubjectTraits:
        """Subject `index`'s traits (index 0: the paper's user, Subject 0)."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise ValueError(f"subject index must be an integer >= 0, got {index!r}")
        if index == 0 or not self.around:
            return SubjectTraits.draw(int(index), self.seed, self.spread)
        centre = self.around[(int(index) - 1) % len(self.around)]
        return SubjectTraits.draw(int(index), self.seed, self.spread, around=centre)


class PracticedSimRig(SimRig):
    """The simulator with the subject's gains, whose vigour the practice effect can change
    between episodes."""

    def set_vigour(self, k_u: float) -> None:
        self.config = replace(self.config, k_u=float(k_u))
        self.user.config = self.config


class SimulatedSubject:
    """A simulated person: their traits, their demonstrations, and a simulator they drive."""

    def __init__(
        self, traits: SubjectTraits, *, seed: int = 0, sim: SimConfig | None = None, duration_scale: float = 1.0
    ) -> None:
        """seed: drives the demonstrations drawn from the style (the rig has its own RNG).
        sim: simulator settings other than the traits (their k_u, k_s, tremor replace its own).
        duration_scale: multiplies the style's demo duration (short demos = short episodes)."""
        if duration_scale <= 0:
            raise ValueError(f"duration_scale must be > 0, got {duration_scale}")
        self.traits = traits
        self.seed = int(seed)
        self.duration_scale = float(duration_scale)
        self.sim = replace(
            sim or SimConfig(),
            k_u=traits.k_u,
            k_s=traits.k_s,
            tremor_mm_s=traits.tremor_mm_s,
            stiffening=traits.stiffening,
        )

    @classmethod
    def from_index(
        cls,
        index: int,
        *,
        population_seed: int = 0,
        seed: int | None = None,
        spread: float = DEFAULT_SPREAD,
        around: tuple[SubjectTraits, ...] = (),
        **kwargs: Any,
    ) -> SimulatedSubject:
        """Subject `index` of `Population(population_seed, spread, around)`; `seed` drives their
        demonstrations (default: the index)."""
        traits = Population(population_seed, spread, around).traits(index)
        return cls(traits, seed=index if seed is None else seed, **kwargs)

    def demonstrations(self, n_per_direction: int) -> DemoSet:
        """Their demonstrations (seeded: the same subject and seed give the same set)."""
        style = replace(
            self.traits.style,
            duration_s=self.traits.style.duration_s * self.duration_scale,
            duration_sd_s=self.traits.style.duration_sd_s * self.duration_scale,
        )
        demos = generate_demos(n_per_direction, seed=self.seed, style=style)
        demos.meta.update(
            {"source": "simulated-subject", "traits": self.traits.to_dict(), "duration_scale": self.duration_scale}
        )
        return demos

    def make_rig(self, demos: DemoSet, seed: int, camera: Camera | None = None) -> PracticedSimRig:
        """A simulator following these demonstrations with this subject's gains; `seed` drives
        its demo draws and tremor (`rig.rng`); `camera`: its scene camera (a `SyntheticCamera`)."""
        return PracticedSimRig(demos, self.sim, seed=seed, camera=camera)

    def practise(self, rig: PracticedSimRig, episodes_done: int) -> float:
        """Apply the practice effect before an episode; returns the vigour k_u used."""
        k_u = self.traits.k_u_after(episodes_done)
        rig.set_vigour(k_u)
        return k_u
