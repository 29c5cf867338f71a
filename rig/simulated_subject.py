"""Simulated subjects: the paper's simulated user (rig.sim) with personal traits, so a whole study
can be run in silico before anyone is booked.

Traits (`SubjectTraits`), drawn from the subject index and a population seed; none of them
encodes an outcome (nothing depends on the condition or the stage):

- demonstration style (`rig.demos.DemoStyle`): clearance over the obstacle (`height_mm`), lateral
  bulge (`side_mm`), how long a demonstration takes (`duration_s`), how much the speed drops at
  the ends (`speed_floor`), between-demo spread (`variability_mm`) and smooth tremor (`tremor_mm`);
- vigour `k_u`: the user's force per length unit of distance to the demo target (eq. 14);
- compliance `k_s`: the user's velocity per unit of total force, own + assistive (eq. 15);
- tremor `tremor_mm_s`: white velocity noise (standard deviation, mm/s);
- practice: vigour grows with the number of episodes performed,
  `k_u(n) = k_u * (1 + practice_gain * (1 - exp(-n / practice_episodes)))`, a function of the
  episodes done only, whatever their condition (the paper saw unassisted time drop from pre to
  post: the subjects learn the task).

Subject 0 is the paper's simulated user (the default DemoStyle, k_u = k_s = 5, no velocity tremor)
with the default practice effect; subjects 1, 2, ... draw their traits from
`numpy.random.default_rng([population_seed, index])` within the ranges documented on
`SubjectTraits.draw`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from rig.demos import DemoSet, DemoStyle, generate_demos
from rig.sim import SimConfig, SimRig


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

    @classmethod
    def draw(cls, index: int, population_seed: int = 0) -> "SubjectTraits":
        """The traits of subject `index`. Index 0 is the paper's simulated user; others draw:

        height_mm U(-10, 20), side_mm U(-20, 20), duration_s U(5.0, 8.5), speed_floor
        U(0.2, 0.5), variability_mm U(1.5, 4.5), tremor_mm U(0.1, 0.5); k_u and k_s
        5 * exp(N(0, 0.15)) clipped to [3.5, 7]; tremor_mm_s U(0, 15); practice_gain
        U(0.05, 0.20); practice_episodes U(30, 90).
        """
        if index < 0:
            raise ValueError(f"subject index must be >= 0, got {index}")
        if index == 0:
            return cls(index=0, style=DemoStyle())
        rng = np.random.default_rng([int(population_seed), int(index)])
        style = DemoStyle(
            height_mm=float(rng.uniform(-10.0, 20.0)),
            side_mm=float(rng.uniform(-20.0, 20.0)),
            duration_s=float(rng.uniform(5.0, 8.5)),
            speed_floor=float(rng.uniform(0.2, 0.5)),
            variability_mm=float(rng.uniform(1.5, 4.5)),
            tremor_mm=float(rng.uniform(0.1, 0.5)),
        )
        gain = lambda: float(np.clip(5.0 * np.exp(rng.normal(0.0, 0.15)), 3.5, 7.0))  # noqa: E731
        return cls(
            index=index, style=style, k_u=gain(), k_s=gain(),
            tremor_mm_s=float(rng.uniform(0.0, 15.0)),
            practice_gain=float(rng.uniform(0.05, 0.20)),
            practice_episodes=float(rng.uniform(30.0, 90.0)),
        )

    def k_u_after(self, episodes_done: int) -> float:
        """Vigour after `episodes_done` episodes (the practice effect)."""
        n = max(int(episodes_done), 0)
        return self.k_u * (1.0 + self.practice_gain * (1.0 - np.exp(-n / self.practice_episodes)))

    def to_dict(self) -> dict:
        return asdict(self)


class PracticedSimRig(SimRig):
    """The simulator with the subject's gains, whose vigour the practice effect can change
    between episodes."""

    def set_vigour(self, k_u: float) -> None:
        self.config = replace(self.config, k_u=float(k_u))
        self.user.config = self.config


class SimulatedSubject:
    """A simulated person: their traits, their demonstrations, and a simulator they drive."""

    def __init__(self, traits: SubjectTraits, *, seed: int = 0, sim: SimConfig | None = None,
                 duration_scale: float = 1.0):
        """seed: drives the demonstrations drawn from the style (the rig has its own RNG).
        sim: simulator settings other than the traits (their k_u, k_s, tremor replace its own).
        duration_scale: multiplies the style's demo duration (short demos = short episodes)."""
        if duration_scale <= 0:
            raise ValueError(f"duration_scale must be > 0, got {duration_scale}")
        self.traits = traits
        self.seed = int(seed)
        self.duration_scale = float(duration_scale)
        self.sim = replace(sim or SimConfig(), k_u=traits.k_u, k_s=traits.k_s,
                           tremor_mm_s=traits.tremor_mm_s)

    @classmethod
    def from_index(cls, index: int, *, population_seed: int = 0, seed: int | None = None,
                   **kwargs) -> "SimulatedSubject":
        traits = SubjectTraits.draw(index, population_seed)
        return cls(traits, seed=index if seed is None else seed, **kwargs)

    def demonstrations(self, n_per_direction: int) -> DemoSet:
        """Their demonstrations (seeded: the same subject and seed give the same set)."""
        style = replace(self.traits.style,
                        duration_s=self.traits.style.duration_s * self.duration_scale,
                        duration_sd_s=self.traits.style.duration_sd_s * self.duration_scale)
        demos = generate_demos(n_per_direction, seed=self.seed, style=style)
        demos.meta.update({"source": "simulated-subject", "traits": self.traits.to_dict(),
                           "duration_scale": self.duration_scale})
        return demos

    def make_rig(self, demos: DemoSet, seed: int, camera=None) -> PracticedSimRig:
        """A simulator following these demonstrations with this subject's gains; `seed` drives
        its demo draws and tremor (`rig.rng`); `camera`: its scene camera (a `SyntheticCamera`)."""
        return PracticedSimRig(demos, self.sim, seed=seed, camera=camera)

    def practise(self, rig: PracticedSimRig, episodes_done: int) -> float:
        """Apply the practice effect before an episode; returns the vigour k_u used."""
        k_u = self.traits.k_u_after(episodes_done)
        rig.set_vigour(k_u)
        return k_u
