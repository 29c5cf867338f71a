"""The words the packages share, defined once (docs/decisions.md, "One vocabulary").

Enums are `StrEnum`s: a member equals its string value, so rows already in a store, plan files
and protocol files keep working, and a member is written to JSON and SQL as its value.
"""

from __future__ import annotations

from enum import StrEnum


class Outcome(StrEnum):
    """An episode's label (the paper's terminal reward, section 3.3): reached the target,
    ended without reaching it, or failed (discarded and repeated, no reward)."""

    SUCCESSFUL = "successful"
    UNSUCCESSFUL = "unsuccessful"
    FAILED = "failed"


OUTCOMES: tuple[str, ...] = tuple(o.value for o in Outcome)
"""The outcome labels in their canonical order."""


class TaskSource(StrEnum):
    """Where the controller's task code comes from: given (the direction, the paper's simulator)
    or decoded from the episode's first camera frame by the frozen VGG16 and a task head."""

    GIVEN = "given"
    CAMERA = "camera"


class RigKind(StrEnum):
    """What a participant drives. The simulator's stored name is ``"sim"``; ``parse`` also takes
    the words people type for it."""

    SIMULATOR = "sim"
    EMULATED = "emulated"
    REAL = "real"

    @classmethod
    def parse(cls, text: str) -> RigKind:
        """``"sim"``, ``"simulated"``, ``"simulator"``, ``"emulated"`` or ``"real"``; anything else
        is refused with the accepted words."""
        word = str(text).strip().lower()
        if word in ("simulated", "simulator"):
            word = "sim"
        try:
            return cls(word)
        except ValueError:
            raise ValueError(f"rig kind must be one of simulated, emulated, real; got {text!r}") from None


# One step of an episode's samples: the columns of `controller.episode.EpisodeResult.samples`
# and of the store's samples table (after its episode_id and step), in this order.
SAMPLE_VALUE_COLUMNS: tuple[str, ...] = (
    "time_s",
    "haptic_x_mm", "haptic_y_mm", "haptic_z_mm",
    "haptic_vx_mm_s", "haptic_vy_mm_s", "haptic_vz_mm_s",
    "force_x_n", "force_y_n", "force_z_n",
    "manip_x_mm", "manip_y_mm", "manip_z_mm",
    "reward",
)  # fmt: skip


class Samples:
    """Named column indices and slices of a samples array (rows: steps, columns:
    SAMPLE_VALUE_COLUMNS): ``samples[:, Samples.HAPTIC_VEL]`` instead of ``samples[:, 4:7]``."""

    TIME = 0
    HAPTIC_POS = slice(1, 4)
    HAPTIC_VEL = slice(4, 7)
    FORCE = slice(7, 10)
    MANIP_POS = slice(10, 13)
    REWARD = 13


def _check_samples() -> None:
    names = SAMPLE_VALUE_COLUMNS
    assert names[Samples.TIME] == "time_s" and names[Samples.REWARD] == "reward"
    assert names[Samples.HAPTIC_POS] == ("haptic_x_mm", "haptic_y_mm", "haptic_z_mm")
    assert names[Samples.HAPTIC_VEL] == ("haptic_vx_mm_s", "haptic_vy_mm_s", "haptic_vz_mm_s")
    assert names[Samples.FORCE] == ("force_x_n", "force_y_n", "force_z_n")
    assert names[Samples.MANIP_POS] == ("manip_x_mm", "manip_y_mm", "manip_z_mm")


_check_samples()

__all__ = ["OUTCOMES", "Outcome", "RigKind", "SAMPLE_VALUE_COLUMNS", "Samples", "TaskSource"]
