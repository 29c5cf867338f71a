"""Familiarization: the subject's demonstrations (recorded once, saved under the data dir and
referenced in the engine state with their sha256), the rig built on them, and the calibration of
the reward's speed threshold x, run again after a rig fault (docs/protocol.md)."""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

from tahsc.controller.training import CalibrationStopped, calibrate_x
from tahsc.files import atomic_write, sha256_hex
from tahsc.protocol.camera import EngineCamera
from tahsc.protocol.context import EngineError, SessionContext
from tahsc.protocol.engine_state import DemosRef, TaskExample
from tahsc.rig.demos import DemoSet
from tahsc.rig.interface import FaultLog, RecordingStopped


class Familiarization:
    """Builds the session's rig on the subject's demonstrations and calibrates x."""

    def __init__(self, ctx: SessionContext, camera: EngineCamera) -> None:
        self.ctx = ctx
        self.camera = camera

    def setup(self) -> None:
        """Record the subject's demonstrations (saved under the data dir, referenced in the
        engine state with their sha256), build the rig on them, and calibrate x. The demos are
        committed before the calibration, so a calibration that a rig fault or an e-stop cut
        short is run again on resume without recording the demonstrations again."""
        ctx = self.ctx
        ref = ctx.s.demos
        if ref is not None:
            path = ctx.store.data_dir / ref.path
            data = path.read_bytes() if path.exists() else b""
            if sha256_hex(data) != ref.sha256:
                raise EngineError(
                    f"demonstrations file {path} of {ctx.subject} is missing or "
                    "does not match its recorded sha256; restore it from a backup"
                )
            ctx.rig = ctx.participant.make_rig(DemoSet.load(path))
            ctx.participant.set_rng_state(ctx.rig, ctx.s.rig_rng)
            if ctx.s.x_mm_s is None:
                self.calibrate()
            return
        fam = ctx.protocol.familiarization
        demos = ctx.participant.record_demonstrations(fam.demos_per_direction)
        demos.meta.update({"subject": ctx.subject, "study": ctx.study, "session_id": ctx.session_id})
        rel = f"demos/{ctx.subject}/session-{ctx.sid:05d}.npz"
        digest = save_demos(demos, ctx.store.data_dir / rel)
        ctx.rig = ctx.participant.make_rig(demos)
        ctx.save_state(replace(ctx.s, demos=DemosRef(rel, digest, fam.demos_per_direction)))
        self.calibrate()

    def calibrate(self) -> None:
        """x from random-force episodes (controller.training.calibrate_x). On a rig that keeps a
        fault log (`rig.interface.FaultLog`: the real and the emulated rig), a calibration during which the rig faulted is run again
        (x would come from cut episodes), at most `max_repeats` times in a row; one that the
        e-stop cut short is refused at once. Either refusal is an EngineError; nothing is stored.
        The participant's `should_stop` (the app's pause) stops it with RecordingStopped, nothing
        stored either."""
        ctx = self.ctx
        rig, participant = ctx.rig, ctx.participant
        participant.before_episode(rig, 0)
        log = rig if isinstance(rig, FaultLog) else None  # the real and the emulated rig
        faults = None if log is None else log.faults
        limit = max(1, ctx.base_config.max_repeats)
        for attempt in range(1, limit + 1):
            seen = len(faults) if faults is not None else 0
            examples: list[TaskExample] = []
            try:
                # the participant's hooks (the app's pause and live view; None in simulation)
                x = calibrate_x(
                    rig,
                    ctx.base_config,
                    seed=ctx.s.calibration_seed,
                    task=self.camera.task(),
                    on_episode=self.camera.calibration_recorder(attempt, examples),
                    should_stop=participant.should_stop,
                    on_step=participant.on_step,
                )
            except CalibrationStopped as e:
                raise RecordingStopped(
                    f"{e} for {ctx.subject}; nothing was stored: continue the session to calibrate again"
                ) from e
            except RuntimeError:  # no motion at all: every episode faulted, or a rig without motion
                if faults is None or len(faults) == seen:
                    raise
            new = list(faults[seen:]) if faults is not None else []
            if log is not None and log.estopped:
                raise EngineError(
                    f"the calibration of x for {ctx.subject} was cut short by the "
                    "e-stop; nothing was stored: continue the session to calibrate "
                    "again"
                )
            if not new:
                break
        else:
            raise EngineError(
                f"{limit} calibrations of x in a row for {ctx.subject} were cut "
                f"short by rig faults (last: {new[-1]}); nothing was stored: check "
                "the rig, then continue the session to calibrate again"
            )
        state = replace(ctx.s, x_mm_s=float(x), rig_rng=participant.rng_state(rig), calibration_attempts=attempt)
        if state.camera is not None:
            state = replace(state, camera=replace(state.camera, calibration=tuple(examples)))
        ctx.save_state(state)


def save_demos(demos: DemoSet, path: Path) -> str:
    """Save the demonstrations to `path` atomically (`tahsc.files.atomic_write`); returns the
    file's sha256."""
    with tempfile.TemporaryDirectory(prefix="tahsc-demos-") as tmp:
        written = demos.save(Path(tmp) / path.name)
        data = written.read_bytes()
    atomic_write(path, data)
    return sha256_hex(data)


__all__ = ["Familiarization", "save_demos"]
