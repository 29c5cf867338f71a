"""The Dobot Magician commands this platform uses: their ids and param layouts (protocol v1.1.x).

Each ``*_request`` function builds a `Request` (id, params, rw and isQueued bits); each
``decode_*`` function turns the params block of the arm's answer into Python values. Layouts are
packed little-endian with no padding (the firmware's ``#pragma pack(1)`` structs). Checked against
Dobot's ``ProtocolID.h`` (V1.2.0) and the ``DobotDll`` sources (see docs/rig.md):

  id  command                    rw  q  request params                    answer params
  10  GetPose                    0   0  -                                 8 float32: x, y, z (mm),
                                                                          r, j1..j4 (deg)
  20  GetAlarmsState             0   0  -                                 the alarm bytes: alarm i
                                                                          is bit i%8 of byte i//8
  20  ClearAllAlarmsState        1   0  -                                 -
  30  Set/GetHOMEParams          1/0 q  float32 x, y, z, r                (uint64 index if queued)
  31  SetHOMECmd                 1   1  uint32 reserved                   uint64 queued index
  62  Set/GetEndEffectorSuctionCup  q   uint8 isCtrlEnable, uint8 isSucked (uint64 index if queued)
  63  Set/GetEndEffectorGripper      q  uint8 isCtrlEnable, uint8 isGripped (uint64 index if q.)
  80  Set/GetPTPJointParams      1/0 q  float32 velocity[4], acceleration[4]
  81  Set/GetPTPCoordinateParams 1/0 q  float32 xyzVelocity, rVelocity, xyzAcceleration,
                                        rAcceleration
  82  Set/GetPTPJumpParams       1/0 q  float32 jumpHeight, zLimit
  83  Set/GetPTPCommonParams     1/0 q  float32 velocityRatio, accelerationRatio
  84  SetPTPCmd                  1   1  uint8 ptpMode; float32 x, y, z, r  uint64 queued index
  90  Set/GetCPParams            1/0 q  float32 planAcc, juncitionVel, acc|period; uint8
                                        realTimeTrack
  91  SetCPCmd                   1   1  uint8 cpMode; float32 x, y, z,    uint64 queued index
                                        velocity|power
 240  SetQueuedCmdStartExec      1   0  -                                 -
 241  SetQueuedCmdStopExec       1   0  -                                 -
 242  SetQueuedCmdForceStopExec  1   0  -                                 -
 245  SetQueuedCmdClear          1   0  -                                 -
 246  GetQueuedCmdCurrentIndex   0   0  -                                 uint64 index
 247  GetQueuedCmdLeftSpace      0   0  -                                 uint32 free slots

(q: the caller chooses isQueued; a queued set command answers its uint64 queue index, an
immediate one an empty block.)

Clearing alarms is id 20 with rw = 1, as the DLL's ``ClearAllAlarmsState`` sends it; there is no
id 21 in ``ProtocolID.h`` (``ProtocolFunctionALARMBase = 20`` holds only ``ProtocolAlarmsState``).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from tahsc.rig.dobot.protocol import FrameError, encode


class CommandId(IntEnum):
    """Protocol command ids (Dobot Magician Communication Protocol v1.1.x)."""

    GET_POSE = 10
    ALARMS_STATE = 20
    """rw = 0: GetAlarmsState; rw = 1: ClearAllAlarmsState."""
    HOME_PARAMS = 30
    HOME_CMD = 31
    END_EFFECTOR_SUCTION_CUP = 62
    END_EFFECTOR_GRIPPER = 63
    PTP_JOINT_PARAMS = 80
    PTP_COORDINATE_PARAMS = 81
    PTP_JUMP_PARAMS = 82
    PTP_COMMON_PARAMS = 83
    PTP_CMD = 84
    CP_PARAMS = 90
    CP_CMD = 91
    QUEUED_CMD_START_EXEC = 240
    QUEUED_CMD_STOP_EXEC = 241
    QUEUED_CMD_FORCE_STOP_EXEC = 242
    QUEUED_CMD_START_DOWNLOAD = 243
    QUEUED_CMD_STOP_DOWNLOAD = 244
    QUEUED_CMD_CLEAR = 245
    QUEUED_CMD_CURRENT_INDEX = 246
    QUEUED_CMD_LEFT_SPACE = 247


def command_name(cmd_id: int) -> str:
    """A readable name for a command id, for error messages (``GetPose (id 10)``)."""
    try:
        return f"{CommandId(cmd_id).name} (id {cmd_id})"
    except ValueError:
        return f"command id {cmd_id}"


class CPMode(IntEnum):
    """SetCPCmd cpMode: how x, y, z are read."""

    RELATIVE = 0
    """x, y, z are a displacement from the end of the previous queued motion, in mm."""
    ABSOLUTE = 1
    """x, y, z are a target position in the arm's base frame, in mm."""


class PTPMode(IntEnum):
    """SetPTPCmd ptpMode (DobotDll's ``PTPMode``): how x, y, z, r are read and how the arm
    moves there (JUMP: up, across, down; MOVJ: joint interpolation; MOVL: a straight line)."""

    JUMP_XYZ = 0
    MOVJ_XYZ = 1
    MOVL_XYZ = 2
    JUMP_ANGLE = 3
    MOVJ_ANGLE = 4
    MOVL_ANGLE = 5
    MOVJ_INC = 6
    """Joint angles, relative to the current ones."""
    MOVL_INC = 7
    """Cartesian, relative, straight line."""
    MOVJ_XYZ_INC = 8
    """Cartesian, relative, joint interpolation."""
    JUMP_MOVL_XYZ = 9


ALARM_STATE_BYTES = 16
"""GetAlarmsState answers 16 bytes: 128 alarm bits (firmware ALARMS_BITS)."""

_POSE = struct.Struct("<8f")
_CP_PARAMS = struct.Struct("<3fB")
_CP_CMD = struct.Struct("<B4f")
_PTP_CMD = struct.Struct("<B4f")
_PTP_JOINT_PARAMS = struct.Struct("<8f")
_FOUR_FLOATS = struct.Struct("<4f")
_TWO_FLOATS = struct.Struct("<2f")
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class Request:
    """One command to send: id, params block and the two ctrl bits."""

    cmd_id: int
    """Command id (see `CommandId`)."""
    params: bytes = b""
    """Packed little-endian params."""
    write: bool = False
    """rw bit: a set/write command."""
    queued: bool = False
    """isQueued bit: the command goes into the arm's queue and answers with a uint64 index."""

    def to_bytes(self) -> bytes:
        """The frame for the wire."""
        return encode(self.cmd_id, self.params, write=self.write, queued=self.queued)

    @property
    def name(self) -> str:
        """Readable command name, for messages."""
        return command_name(self.cmd_id)


@dataclass(frozen=True)
class Pose:
    """GetPose answer: tip position and joint angles."""

    x_mm: float
    y_mm: float
    z_mm: float
    r_deg: float
    """End-effector rotation (j1 + j4)."""
    joints_deg: tuple[float, float, float, float]
    """Base, rear arm, forearm, end-effector servo angles."""

    @property
    def position_mm(self) -> np.ndarray:
        """Tip position (x, y, z), shape (3,), in the arm's base frame."""
        return np.array([self.x_mm, self.y_mm, self.z_mm], dtype=np.float64)


@dataclass(frozen=True)
class CPParams:
    """SetCPParams: the continuous-path planner's limits (float32 x3 + uint8)."""

    plan_acc_mm_s2: float = 1000.0
    """planAcc: the largest acceleration the planner plans with."""
    junction_vel_mm_s: float = 100.0
    """juncitionVel (sic, in the firmware): the largest speed change allowed at a junction
    between two segments."""
    acc_or_period: float = 1000.0
    """acc (mm/s^2, the largest actual acceleration) when `real_time_track` is False; period
    (ms, the interpolation period) when it is True. The firmware stores both in one union."""
    real_time_track: bool = False
    """realTimeTrack: False = look-ahead planning of the queued path, True = real-time mode."""


# --------------------------------------------------------------------------------------------
# requests


def get_pose_request() -> Request:
    """GetPose (10): read the tip pose and joint angles."""
    return Request(CommandId.GET_POSE)


def get_alarms_request() -> Request:
    """GetAlarmsState (20): read the 128 alarm bits."""
    return Request(CommandId.ALARMS_STATE)


def clear_alarms_request() -> Request:
    """ClearAllAlarmsState (20, rw=1): clear every alarm bit."""
    return Request(CommandId.ALARMS_STATE, write=True)


def home_request() -> Request:
    """SetHOMECmd (31, queued): run the homing procedure. Params: uint32 reserved = 0."""
    return Request(CommandId.HOME_CMD, _U32.pack(0), write=True, queued=True)


def suction_cup_request(on: bool, *, enabled: bool = True, queued: bool = False) -> Request:
    """SetEndEffectorSuctionCup (62): uint8 isCtrlEnable, uint8 isSucked."""
    params = bytes((int(enabled), int(on)))
    return Request(CommandId.END_EFFECTOR_SUCTION_CUP, params, write=True, queued=queued)


def gripper_request(closed: bool, *, enabled: bool = True, queued: bool = False) -> Request:
    """SetEndEffectorGripper (63): uint8 isCtrlEnable, uint8 isGripped."""
    params = bytes((int(enabled), int(closed)))
    return Request(CommandId.END_EFFECTOR_GRIPPER, params, write=True, queued=queued)


def end_effector_get_request(cmd_id: int) -> Request:
    """Read the suction cup (62) or gripper (63) state: answers (enable, on) as two uint8."""
    if cmd_id not in (CommandId.END_EFFECTOR_SUCTION_CUP, CommandId.END_EFFECTOR_GRIPPER):
        raise ValueError(f"{command_name(cmd_id)} is not an end-effector command (62 or 63)")
    return Request(cmd_id)


def cp_params_request(params: CPParams, *, queued: bool = False) -> Request:
    """SetCPParams (90): float32 planAcc, junctionVel, acc|period; uint8 realTimeTrack."""
    return Request(CommandId.CP_PARAMS, encode_cp_params(params), write=True, queued=queued)


def get_cp_params_request() -> Request:
    """GetCPParams (90, rw=0)."""
    return Request(CommandId.CP_PARAMS)


def cp_cmd_request(
    x_mm: float, y_mm: float, z_mm: float, velocity_mm_s: float, *, mode: CPMode = CPMode.RELATIVE
) -> Request:
    """SetCPCmd (91, queued): uint8 cpMode; float32 x, y, z; float32 velocity (mm/s).

    Raises:
        ValueError: a non-finite coordinate or velocity (it must never reach the arm).
    """
    values = (x_mm, y_mm, z_mm, velocity_mm_s)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"SetCPCmd with a non-finite value {values}: refusing to send it")
    return Request(CommandId.CP_CMD, _CP_CMD.pack(int(mode), *map(float, values)), write=True, queued=True)


def queue_start_request() -> Request:
    """SetQueuedCmdStartExec (240): start executing the command queue."""
    return Request(CommandId.QUEUED_CMD_START_EXEC, write=True)


def queue_stop_request() -> Request:
    """SetQueuedCmdStopExec (241): stop executing the queue after the current command."""
    return Request(CommandId.QUEUED_CMD_STOP_EXEC, write=True)


def queue_force_stop_request() -> Request:
    """SetQueuedCmdForceStopExec (242): stop the queue now, aborting the current command."""
    return Request(CommandId.QUEUED_CMD_FORCE_STOP_EXEC, write=True)


def queue_clear_request() -> Request:
    """SetQueuedCmdClear (245): drop every queued command."""
    return Request(CommandId.QUEUED_CMD_CLEAR, write=True)


def current_index_request() -> Request:
    """GetQueuedCmdCurrentIndex (246): index of the last queued command the arm finished."""
    return Request(CommandId.QUEUED_CMD_CURRENT_INDEX)


def left_space_request() -> Request:
    """GetQueuedCmdLeftSpace (247): free slots in the command queue."""
    return Request(CommandId.QUEUED_CMD_LEFT_SPACE)


# --------------------------------------------------------------------------------------------
# param blocks and answers


def _expect_len(what: str, params: bytes, n: int) -> None:
    if len(params) != n:
        raise FrameError(f"Dobot answer to {what} has {len(params)} param bytes, expected {n}")


def encode_pose(pose: Pose) -> bytes:
    """The GetPose answer block (used by the emulator)."""
    return _POSE.pack(pose.x_mm, pose.y_mm, pose.z_mm, pose.r_deg, *pose.joints_deg)


def decode_pose(params: bytes) -> Pose:
    """GetPose answer: 8 float32 = x, y, z, r, j1, j2, j3, j4."""
    _expect_len("GetPose", params, _POSE.size)
    x, y, z, r, *joints = _POSE.unpack(params)
    return Pose(x, y, z, r, (joints[0], joints[1], joints[2], joints[3]))


def encode_alarms(codes: set[int] | frozenset[int], n_bytes: int = ALARM_STATE_BYTES) -> bytes:
    """The GetAlarmsState block: bit ``code`` set for each alarm code (used by the emulator)."""
    state = bytearray(n_bytes)
    for code in codes:
        if not 0 <= code < 8 * n_bytes:
            raise ValueError(f"alarm code {code} outside 0..{8 * n_bytes - 1}")
        state[code // 8] |= 1 << (code % 8)
    return bytes(state)


def decode_alarms(params: bytes) -> frozenset[int]:
    """GetAlarmsState answer: the set alarm codes (bit i of the block, LSB first in each byte).

    Accepts any length (firmwares differ: 16 bytes on the Magician, 32 in some documents)."""
    return frozenset(8 * i + bit for i, byte in enumerate(params) for bit in range(8) if byte & (1 << bit))


def encode_cp_params(params: CPParams) -> bytes:
    """The SetCPParams / GetCPParams block."""
    return _CP_PARAMS.pack(
        params.plan_acc_mm_s2,
        params.junction_vel_mm_s,
        params.acc_or_period,
        int(params.real_time_track),
    )


def decode_cp_params(params: bytes) -> CPParams:
    """The SetCPParams / GetCPParams block."""
    _expect_len("CPParams", params, _CP_PARAMS.size)
    plan_acc, junction, acc, rt = _CP_PARAMS.unpack(params)
    return CPParams(plan_acc, junction, acc, bool(rt))


def decode_cp_cmd(params: bytes) -> tuple[CPMode, float, float, float, float]:
    """A SetCPCmd block: (mode, x, y, z, velocity). Raises FrameError on a wrong size or mode."""
    _expect_len("SetCPCmd", params, _CP_CMD.size)
    mode, x, y, z, v = _CP_CMD.unpack(params)
    if mode not in (CPMode.RELATIVE, CPMode.ABSOLUTE):
        raise FrameError(f"SetCPCmd cpMode {mode} is neither 0 (relative) nor 1 (absolute)")
    return CPMode(mode), x, y, z, v


def encode_index(index: int) -> bytes:
    """A uint64 queued-command index block."""
    return _U64.pack(index)


def decode_index(params: bytes, what: str = "a queued command") -> int:
    """A uint64 queued-command index (answer to a queued command, or to 246)."""
    _expect_len(what, params, _U64.size)
    return _U64.unpack(params)[0]


def encode_left_space(slots: int) -> bytes:
    """The GetQueuedCmdLeftSpace answer block (uint32)."""
    return _U32.pack(slots)


def decode_left_space(params: bytes) -> int:
    """GetQueuedCmdLeftSpace answer: uint32 free slots."""
    _expect_len("GetQueuedCmdLeftSpace", params, _U32.size)
    return _U32.unpack(params)[0]


def decode_end_effector(params: bytes) -> tuple[bool, bool]:
    """Suction cup / gripper state: (control enabled, sucking/gripping)."""
    _expect_len("an end-effector read", params, 2)
    return bool(params[0]), bool(params[1])


# --------------------------------------------------------------------------------------------
# point-to-point (PTP) moves: what common clients (the DLL, pydobot, pydobotplus) use


@dataclass(frozen=True)
class PTPJointParams:
    """SetPTPJointParams (80): per-joint speed and acceleration limits of PTP moves."""

    velocity_deg_s: tuple[float, float, float, float] = (200.0, 200.0, 200.0, 200.0)
    """velocity[4]: j1..j4, deg/s."""
    acceleration_deg_s2: tuple[float, float, float, float] = (200.0, 200.0, 200.0, 200.0)
    """acceleration[4]: j1..j4, deg/s^2."""


@dataclass(frozen=True)
class PTPCoordinateParams:
    """SetPTPCoordinateParams (81): Cartesian speed and acceleration of PTP moves."""

    xyz_velocity_mm_s: float = 200.0
    """xyzVelocity."""
    r_velocity_deg_s: float = 200.0
    """rVelocity."""
    xyz_acceleration_mm_s2: float = 200.0
    """xyzAcceleration."""
    r_acceleration_deg_s2: float = 200.0
    """rAcceleration."""


@dataclass(frozen=True)
class PTPJumpParams:
    """SetPTPJumpParams (82): the lift of JUMP moves."""

    jump_height_mm: float = 20.0
    """jumpHeight: how far the tip rises before going across."""
    z_limit_mm: float = 100.0
    """zLimit: the highest the tip may rise."""


@dataclass(frozen=True)
class PTPCommonParams:
    """SetPTPCommonParams (83): ratios (percent) applied to the joint and coordinate limits."""

    velocity_ratio: float = 100.0
    """velocityRatio, %."""
    acceleration_ratio: float = 100.0
    """accelerationRatio, %."""


@dataclass(frozen=True)
class PTPCmd:
    """SetPTPCmd (84): uint8 ptpMode; float32 x, y, z, r."""

    mode: PTPMode
    x: float
    """mm (or j1 in deg for the angle modes)."""
    y: float
    z: float
    r: float


def encode_ptp_joint_params(p: PTPJointParams) -> bytes:
    """The SetPTPJointParams block: float32 velocity[4], acceleration[4]."""
    return _PTP_JOINT_PARAMS.pack(*p.velocity_deg_s, *p.acceleration_deg_s2)


def decode_ptp_joint_params(params: bytes) -> PTPJointParams:
    """The SetPTPJointParams / GetPTPJointParams block."""
    _expect_len("PTPJointParams", params, _PTP_JOINT_PARAMS.size)
    v = _PTP_JOINT_PARAMS.unpack(params)
    return PTPJointParams((v[0], v[1], v[2], v[3]), (v[4], v[5], v[6], v[7]))


def encode_ptp_coordinate_params(p: PTPCoordinateParams) -> bytes:
    """The SetPTPCoordinateParams block: float32 xyzVelocity, rVelocity, xyzAcceleration,
    rAcceleration."""
    return _FOUR_FLOATS.pack(p.xyz_velocity_mm_s, p.r_velocity_deg_s, p.xyz_acceleration_mm_s2, p.r_acceleration_deg_s2)


def decode_ptp_coordinate_params(params: bytes) -> PTPCoordinateParams:
    """The SetPTPCoordinateParams / GetPTPCoordinateParams block."""
    _expect_len("PTPCoordinateParams", params, _FOUR_FLOATS.size)
    return PTPCoordinateParams(*_FOUR_FLOATS.unpack(params))


def encode_ptp_jump_params(p: PTPJumpParams) -> bytes:
    """The SetPTPJumpParams block: float32 jumpHeight, zLimit."""
    return _TWO_FLOATS.pack(p.jump_height_mm, p.z_limit_mm)


def decode_ptp_jump_params(params: bytes) -> PTPJumpParams:
    """The SetPTPJumpParams / GetPTPJumpParams block."""
    _expect_len("PTPJumpParams", params, _TWO_FLOATS.size)
    return PTPJumpParams(*_TWO_FLOATS.unpack(params))


def encode_ptp_common_params(p: PTPCommonParams) -> bytes:
    """The SetPTPCommonParams block: float32 velocityRatio, accelerationRatio."""
    return _TWO_FLOATS.pack(p.velocity_ratio, p.acceleration_ratio)


def decode_ptp_common_params(params: bytes) -> PTPCommonParams:
    """The SetPTPCommonParams / GetPTPCommonParams block."""
    _expect_len("PTPCommonParams", params, _TWO_FLOATS.size)
    return PTPCommonParams(*_TWO_FLOATS.unpack(params))


def encode_ptp_cmd(c: PTPCmd) -> bytes:
    """The SetPTPCmd block: uint8 ptpMode; float32 x, y, z, r."""
    return _PTP_CMD.pack(int(c.mode), c.x, c.y, c.z, c.r)


def decode_ptp_cmd(params: bytes) -> PTPCmd:
    """A SetPTPCmd block. Raises FrameError on a wrong size or an unknown mode."""
    _expect_len("SetPTPCmd", params, _PTP_CMD.size)
    mode, x, y, z, r = _PTP_CMD.unpack(params)
    try:
        m = PTPMode(mode)
    except ValueError:
        raise FrameError(f"SetPTPCmd ptpMode {mode} is not one of 0..9") from None
    return PTPCmd(m, x, y, z, r)


def encode_home_params(x_mm: float, y_mm: float, z_mm: float, r_deg: float) -> bytes:
    """The SetHOMEParams block: float32 x, y, z, r (where homing ends)."""
    return _FOUR_FLOATS.pack(x_mm, y_mm, z_mm, r_deg)


def decode_home_params(params: bytes) -> tuple[float, float, float, float]:
    """The SetHOMEParams / GetHOMEParams block: (x, y, z, r)."""
    _expect_len("HOMEParams", params, _FOUR_FLOATS.size)
    x, y, z, r = _FOUR_FLOATS.unpack(params)
    return x, y, z, r


def ptp_cmd_request(cmd: PTPCmd) -> Request:
    """SetPTPCmd (84, queued).

    Raises:
        ValueError: a non-finite coordinate (it must never reach the arm).
    """
    if not all(math.isfinite(v) for v in (cmd.x, cmd.y, cmd.z, cmd.r)):
        raise ValueError(f"SetPTPCmd with a non-finite value {cmd}: refusing to send it")
    return Request(CommandId.PTP_CMD, encode_ptp_cmd(cmd), write=True, queued=True)


def ptp_coordinate_params_request(p: PTPCoordinateParams, *, queued: bool = False) -> Request:
    """SetPTPCoordinateParams (81)."""
    return Request(CommandId.PTP_COORDINATE_PARAMS, encode_ptp_coordinate_params(p), write=True, queued=queued)


def ptp_common_params_request(p: PTPCommonParams, *, queued: bool = False) -> Request:
    """SetPTPCommonParams (83)."""
    return Request(CommandId.PTP_COMMON_PARAMS, encode_ptp_common_params(p), write=True, queued=queued)
