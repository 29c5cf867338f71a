"""Demonstration datasets: the file format the simulator reads and the real rig records, and a
seeded generator of synthetic pick-and-place-over-an-obstacle demos in both directions.

File format (`.npz`, loadable with `np.load(path, allow_pickle=False)`):

    haptic_mm    float64 (T, 3)  all demos' haptic tip positions, concatenated, Touch base frame
    manip_mm     float64 (T, 3)  the manipulator tip positions at the same samples, Dobot base frame
    offsets      int64  (N+1,)   demo i is rows offsets[i]:offsets[i+1]
    direction    int64  (N,)     +1 initial point -> goal, -1 goal -> initial point
    dt_s         float64 ()      sampling period of the recording
    meta_json    str     ()      JSON: {"format": "tahsc-demos/1", "source": ..., "xi": ..., ...}

A demo is a *successful* execution: it starts on its start platform and ends on the other one.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "tahsc-demos/1"


@dataclass(frozen=True)
class Demo:
    """One demonstration: both sides' tip positions at the same samples."""

    haptic_mm: np.ndarray
    manip_mm: np.ndarray
    direction: int


@dataclass
class DemoSet:
    """A set of demonstrations, both directions."""

    demos: list[Demo]
    dt_s: float = 0.01
    meta: dict[str, Any] = field(default_factory=dict)

    def of_direction(self, direction: int) -> list[Demo]:
        return [d for d in self.demos if d.direction == direction]

    def start_goal(self, direction: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mean first and last points of the demos of one direction (master start, master goal,
        slave start, slave goal), as the paper's simulator defines them."""
        ds = self.of_direction(direction)
        if not ds:
            raise ValueError(f"the demo set has no demo in direction {direction:+d}")
        hs = np.mean([d.haptic_mm[0] for d in ds], axis=0)
        hg = np.mean([d.haptic_mm[-1] for d in ds], axis=0)
        ms = np.mean([d.manip_mm[0] for d in ds], axis=0)
        mg = np.mean([d.manip_mm[-1] for d in ds], axis=0)
        return hs, hg, ms, mg

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        lens = [len(d.haptic_mm) for d in self.demos]
        meta = {"format": FORMAT, **self.meta}
        np.savez_compressed(
            path,
            haptic_mm=np.concatenate([d.haptic_mm for d in self.demos]).astype(np.float64),
            manip_mm=np.concatenate([d.manip_mm for d in self.demos]).astype(np.float64),
            offsets=np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
            direction=np.array([d.direction for d in self.demos], dtype=np.int64),
            dt_s=np.float64(self.dt_s),
            meta_json=np.array(json.dumps(meta)),
        )
        return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> DemoSet:
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a demo file ({e})") from e
        need = ["haptic_mm", "manip_mm", "offsets", "direction", "dt_s", "meta_json"]
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ValueError(f"{path}: demo file lacks the arrays {missing} (format {FORMAT})")
        h, m, off, dirs = z["haptic_mm"], z["manip_mm"], z["offsets"], z["direction"]
        if h.ndim != 2 or h.shape[1] != 3 or m.shape != h.shape:
            raise ValueError(f"{path}: haptic_mm and manip_mm must both be (T, 3); got {h.shape}, {m.shape}")
        if len(off) != len(dirs) + 1 or off[0] != 0 or off[-1] != len(h) or np.any(np.diff(off) < 2):
            raise ValueError(f"{path}: offsets must run 0..T with one demo per direction entry, each >= 2 samples")
        if not set(np.unique(dirs)) <= {-1, 1}:
            raise ValueError(f"{path}: direction must be +1 or -1, got {sorted(set(dirs.tolist()))}")
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(m))):
            raise ValueError(f"{path}: demo positions contain non-finite values")
        meta = json.loads(str(z["meta_json"]))
        demos = [
            Demo(h[off[i] : off[i + 1]].copy(), m[off[i] : off[i + 1]].copy(), int(dirs[i])) for i in range(len(dirs))
        ]
        return cls(demos=demos, dt_s=float(z["dt_s"]), meta=meta)


@dataclass(frozen=True)
class TaskGeometry:
    """The pick-and-place-over-an-obstacle scene, in the Touch base frame (mm), and the fixed map
    to the Dobot base frame used when the synthetic demos are generated (p_M = xi p_H + offset)."""

    platform_a_mm: tuple[float, float, float] = (-55.0, 0.0, -20.0)
    """Initial point (ball's start platform for direction +1)."""
    platform_b_mm: tuple[float, float, float] = (55.0, 0.0, -20.0)
    """Goal point."""
    obstacle_height_mm: float = 45.0
    """How far above the platforms the path must rise to clear the obstacle."""
    xi: float = 1.5
    """Workspace scale factor from haptic to manipulator (eq. 2)."""
    offset_mm: tuple[float, float, float] = (230.0, 0.0, 10.0)
    """Workspace offset from haptic to manipulator (eq. 2), Dobot base frame."""


@dataclass(frozen=True)
class DemoStyle:
    """How one (simulated) person demonstrates. Every field is a trait, none encodes an outcome."""

    height_mm: float = 0.0
    """Extra clearance over the obstacle (added to the scene's obstacle height)."""
    side_mm: float = 0.0
    """Lateral (y) bulge of the path at mid-way; + = to the device's left."""
    duration_s: float = 6.5
    """Mean duration of a demonstration at the recording rate."""
    duration_sd_s: float = 0.4
    """Spread of the duration between demos."""
    speed_floor: float = 0.35
    """Minimum of the speed profile relative to its mean (0 = a minimum-jerk start/stop)."""
    variability_mm: float = 3.0
    """Between-demo spread of height and lateral bulge."""
    endpoint_sd_mm: float = 0.6
    """Spread of where the demos start and end on the platforms."""
    tremor_mm: float = 0.2
    """Amplitude of smooth within-demo tremor."""
    back_height_mm: float = 0.0
    """Extra clearance on the way back (direction -1) over the way out: a different path out
    than back."""
    back_side_mm: float = 0.0
    """Lateral bulge on the way back (direction -1) minus the way out's: + = further to the
    device's left on the way back (a loop when it has the opposite sign of side_mm)."""


def speed_profile(n: int, floor: float) -> np.ndarray:
    """Normalised path parameter s in [0, 1] at n samples: a bell-shaped speed with a floor."""
    tau = np.linspace(0.0, 1.0, n)
    speed = floor + (1.0 - floor) * np.sin(np.pi * tau) ** 2
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]))])
    return s / s[-1]


def _path(s: np.ndarray, a: np.ndarray, b: np.ndarray, lift_mm: float, side_mm: float) -> np.ndarray:
    """Over-the-obstacle path from a to b: rise, cross, descend (smooth in s)."""
    # the lift rises fast, stays up over the obstacle and falls fast: a flattened sine
    lift = np.clip(1.6 * np.sin(np.pi * s), 0.0, 1.0) ** 1.0
    lift = 0.5 - 0.5 * np.cos(np.pi * lift)
    # the horizontal progress lags at the ends (the hand goes up before it goes across)
    u = s - 0.08 * np.sin(2 * np.pi * s)
    p = a[None, :] + (b - a)[None, :] * u[:, None]
    p[:, 2] += lift_mm * lift
    p[:, 1] += side_mm * np.sin(np.pi * s)
    return p


def generate_demos(
    n_per_direction: int = 10,
    seed: int = 0,
    style: DemoStyle | None = None,
    geometry: TaskGeometry | None = None,
    dt_s: float = 0.01,
) -> DemoSet:
    """Seeded synthetic demonstrations of the pick-and-place task, in both directions.

    The haptic path is recorded at `dt_s`; the manipulator side is the exact image under the
    teleoperation map (what a well-tuned teleoperation records when the arm keeps up).
    """
    style = style or DemoStyle()
    geo = geometry or TaskGeometry()
    rng = np.random.default_rng(seed)
    pa, pb = np.array(geo.platform_a_mm), np.array(geo.platform_b_mm)
    xi, off = geo.xi, np.array(geo.offset_mm)
    demos = []
    for direction in (1, -1):
        a, b = (pa, pb) if direction == 1 else (pb, pa)
        for _ in range(n_per_direction):
            n = max(50, int(round(rng.normal(style.duration_s, style.duration_sd_s) / dt_s)))
            s = speed_profile(n, style.speed_floor)
            a_i = a + rng.normal(0, style.endpoint_sd_mm, 3)
            b_i = b + rng.normal(0, style.endpoint_sd_mm, 3)
            lift = geo.obstacle_height_mm + style.height_mm + rng.normal(0, style.variability_mm)
            side = style.side_mm + rng.normal(0, style.variability_mm)
            if direction == -1:  # the way back may differ (adding 0.0 leaves a demo as it was)
                lift += style.back_height_mm
                side += style.back_side_mm
            p = _path(s, a_i, b_i, lift, side)
            # smooth tremor that vanishes at the end points (the ball rests on the platforms)
            k = np.arange(n) / n
            for axis in range(3):
                ph, fr = rng.uniform(0, 2 * np.pi), rng.uniform(3, 7)
                p[:, axis] += style.tremor_mm * np.sin(2 * np.pi * fr * k + ph) * np.sin(np.pi * k)
            demos.append(Demo(haptic_mm=p, manip_mm=xi * p + off, direction=direction))
    meta = {
        "source": "synthetic",
        "seed": seed,
        "style": asdict(style),
        "geometry": asdict(geo),
        "xi": xi,
        "offset_mm": list(off),
    }
    return DemoSet(demos=demos, dt_s=dt_s, meta=meta)


def default_demo_path() -> Path:
    """The shipped default dataset (generated by `generate_demos()` with its defaults)."""
    return Path(__file__).with_name("data") / "default_demos.npz"


def default_demos() -> DemoSet:
    """The shipped default dataset; regenerated from its seed when the file is missing."""
    p = default_demo_path()
    return DemoSet.load(p) if p.exists() else generate_demos()
