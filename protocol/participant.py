"""Who sits at the master side, as the engine sees them: where their demonstrations come from,
the rig they drive, and what changes between episodes.

- `Participant`: the engine's interface to a subject at a rig.
- `SimulatedParticipant`: a `rig.simulated_subject.SimulatedSubject` driving the simulator.
- A subject at the real-time rig (real or emulated) is built in rig/ (`rig.assembly.participant`,
  `rig.assembly.RigParticipant`): this package imports no device module (docs/rig.md, "Rig
  assembly").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tahsc.rig.demos import DemoSet
from tahsc.rig.interface import RecordingStopped, Rig, rig_rng_state, set_rig_rng_state
from tahsc.rig.simulated_subject import PracticedSimRig, SimulatedSubject
from tahsc.rig.synthetic_camera import SyntheticCamera
from tahsc.vocabulary import RigKind

__all__ = ["Participant", "RecordingStopped", "SimulatedParticipant"]


@runtime_checkable
class Participant(Protocol):
    """The engine's view of a subject at a rig: `SimulatedParticipant` (the simulator),
    `rig.assembly.RigParticipant` (the real-time rig, real or emulated). The members after
    `describe` are what the engine and the operator's app call on every participant; a
    participant without a device (the simulator) implements them as no-ops."""

    @property
    def rig_name(self) -> str:
        """Stored with the session: `sim`, `emulated` or `real` (a `RigKind` value)."""
        ...

    @property
    def has_camera(self) -> bool:
        """The rig has a scene camera (the camera task source needs one)."""
        ...

    should_stop: Callable[[], bool] | None
    """The familiarization recording's stop test (the app's pause), set by `observe`."""

    on_step: Callable[[int, np.ndarray], None] | None
    """The familiarization recording's live view, set by `observe`."""

    def record_demonstrations(self, n_per_direction: int) -> DemoSet:
        """Familiarization: the subject's demonstrations in the simulator's demo format. May
        raise `RecordingStopped` (the app's pause or e-stop)."""
        ...

    def make_rig(self, demos: DemoSet) -> Rig:
        """The rig the session drives (a simulator follows `demos`)."""
        ...

    def before_episode(self, rig: Rig, episodes_done: int) -> dict[str, Any]:
        """Called before every episode with the number of non-failed episodes done in the
        session; returns what to record in the episode's info."""
        ...

    def rng_state(self, rig: Rig) -> dict[str, Any] | None:
        """The rig's random state (JSON-ready), or None for a rig without one."""
        ...

    def set_rng_state(self, rig: Rig, state: dict[str, Any] | None) -> None: ...

    def describe(self) -> dict[str, Any]:
        """What to record about the participant (a simulated subject's traits)."""
        ...

    def observe(
        self, *, should_stop: Callable[[], bool] | None = None, on_step: Callable[[int, np.ndarray], None] | None = None
    ) -> None:
        """Hooks for the familiarization recording: a stop test and a live view."""
        ...

    def close(self) -> None:
        """Release the rig's devices (force off, arm stopped); idempotent."""
        ...

    def estop(self, reason: str = "e-stop from the app") -> None:
        """Emergency stop from any thread: force off, arm stopped; latched."""
        ...

    def clear_estop(self) -> None: ...


class SimulatedParticipant:
    """A simulated subject driving the simulator. It has no device: `observe`, `close`, `estop`
    and `clear_estop` do nothing (the simulator stops between steps on the engine's stop test)."""

    rig_name: str = RigKind.SIMULATOR.value

    def __init__(self, subject: SimulatedSubject, rig_seed: int, camera_seed: int | None = None) -> None:
        """camera_seed: the simulator gets a `SyntheticCamera(camera_seed)` (the camera task
        source); None: no camera."""
        self.subject = subject
        self.rig_seed = int(rig_seed)
        self.camera_seed = None if camera_seed is None else int(camera_seed)
        self.should_stop: Callable[[], bool] | None = None
        """Always None (see `observe`)."""
        self.on_step: Callable[[int, np.ndarray], None] | None = None

    @property
    def has_camera(self) -> bool:
        return self.camera_seed is not None

    def record_demonstrations(self, n_per_direction: int) -> DemoSet:
        return self.subject.demonstrations(n_per_direction)

    def make_rig(self, demos: DemoSet) -> PracticedSimRig:
        camera = None if self.camera_seed is None else SyntheticCamera(self.camera_seed)
        return self.subject.make_rig(demos, seed=self.rig_seed, camera=camera)

    def before_episode(self, rig: Rig, episodes_done: int) -> dict[str, Any]:
        if not isinstance(rig, PracticedSimRig):
            raise TypeError(
                f"a simulated participant drives the simulator its make_rig built, not a {type(rig).__name__}"
            )
        return {"k_u": self.subject.practise(rig, episodes_done)}

    def rng_state(self, rig: Rig) -> dict[str, Any] | None:
        return rig_rng_state(rig)

    def set_rng_state(self, rig: Rig, state: dict[str, Any] | None) -> None:
        set_rig_rng_state(rig, state)

    def describe(self) -> dict[str, Any]:
        out = {
            "simulated": True,
            "traits": self.subject.traits.to_dict(),
            "demo_seed": self.subject.seed,
            "rig_seed": self.rig_seed,
            "duration_scale": self.subject.duration_scale,
        }
        if self.camera_seed is not None:
            out["camera"] = {"kind": "synthetic", "seed": self.camera_seed}
        return out

    def observe(
        self, *, should_stop: Callable[[], bool] | None = None, on_step: Callable[[int, np.ndarray], None] | None = None
    ) -> None:
        """Ignored: the simulator's familiarization draws demonstrations (it records no
        episodes) and its calibration runs to its end, so its hooks stay None."""

    def close(self) -> None:
        """Nothing to release."""

    def estop(self, reason: str = "e-stop from the app") -> None:
        """No device to stop."""

    def clear_estop(self) -> None:
        """No device to stop."""
