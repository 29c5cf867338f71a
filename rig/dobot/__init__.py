"""The Dobot Magician (slave side): serial protocol, driver and emulator.

- `rig.dobot.protocol`: framing (`encode`, `decode`, `FrameParser`).
- `rig.dobot.commands`: command ids and param layouts.
- `rig.dobot.link`: request/answer over pyserial (`DobotLink`).
- `rig.dobot.slave`: `DobotSlave`, the `rig.interface.SlaveSide` that streams CP segments.
- `rig.dobot.emulator`: `DobotEmulator`, the arm on a pseudo-terminal.
"""

from tahsc.rig.dobot.alarms import Alarm, describe_alarms
from tahsc.rig.dobot.commands import CommandId, CPMode, CPParams, Pose
from tahsc.rig.dobot.emulator import DobotEmulator, EmulatorConfig
from tahsc.rig.dobot.link import DobotLink, DobotProtocolError, DobotTimeout
from tahsc.rig.dobot.protocol import (
    ChecksumError,
    Frame,
    FrameError,
    FrameParser,
    IncompleteFrameError,
    decode,
    encode,
)
from tahsc.rig.dobot.slave import DobotAlarm, DobotConfig, DobotSlave, WorkspaceBox

__all__ = [
    "Alarm",
    "ChecksumError",
    "CommandId",
    "CPMode",
    "CPParams",
    "DobotAlarm",
    "DobotConfig",
    "DobotEmulator",
    "DobotLink",
    "DobotProtocolError",
    "DobotSlave",
    "DobotTimeout",
    "EmulatorConfig",
    "Frame",
    "FrameError",
    "FrameParser",
    "IncompleteFrameError",
    "Pose",
    "WorkspaceBox",
    "decode",
    "describe_alarms",
    "encode",
]
