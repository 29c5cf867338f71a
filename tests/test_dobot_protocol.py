"""Dobot protocol framing and param layouts against hand-computed byte strings."""

from __future__ import annotations

import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tahsc.rig.dobot import commands as cmd
from tahsc.rig.dobot.alarms import Alarm, describe_alarms
from tahsc.rig.dobot.commands import CPMode, CPParams
from tahsc.rig.dobot.protocol import (
    ChecksumError,
    Frame,
    FrameError,
    FrameParser,
    IncompleteFrameError,
    checksum,
    decode,
    encode,
)


def h(s: str) -> bytes:
    return bytes.fromhex(s)


# ---------------------------------------------------------------------------------------------
# encode: every vector below was summed by hand: checksum = (256 - (id + ctrl + params)) % 256


@pytest.mark.parametrize(
    "frame, expected",
    [
        # GetPose: 256 - 0x0A = 0xF6
        (encode(10), "AA AA 02 0A 00 F6"),
        # ClearAllAlarmsState (rw): 256 - (0x15 + 1) = 0xEA
        (encode(21, write=True), "AA AA 02 15 01 EA"),
        # SetQueuedCmdForceStopExec: 256 - (0xF2 + 1) = 0x0D
        (encode(242, write=True), "AA AA 02 F2 01 0D"),
        # SetQueuedCmdClear: 256 - (0xF5 + 1) = 0x0A
        (encode(245, write=True), "AA AA 02 F5 01 0A"),
        # GetQueuedCmdCurrentIndex / LeftSpace
        (encode(246), "AA AA 02 F6 00 0A"),
        (encode(247), "AA AA 02 F7 00 09"),
        # SetPTPCmd mode 1, x = 250.0f (00 00 7A 43): the example on the Dobot forum
        (
            encode(84, h("01 0000 7A43 00000000 00000000 00000000"), write=True, queued=True),
            "AA AA 13 54 03 01 00 00 7A 43 00 00 00 00 00 00 00 00 00 00 00 00 EB",
        ),
    ],
)
def test_encode_matches_hand_computed_bytes(frame: bytes, expected: str) -> None:
    assert frame == h(expected)


def test_typed_requests_match_hand_computed_bytes() -> None:
    # SetHOMECmd, queued, uint32 reserved: 256 - (0x1F + 3) = 0xDE
    assert cmd.home_request().to_bytes() == h("AA AA 06 1F 03 00 00 00 00 DE")
    # SetEndEffectorSuctionCup(enable=1, suck=1), not queued: 256 - (0x3E + 1 + 1 + 1) = 0xBF
    assert cmd.suction_cup_request(True).to_bytes() == h("AA AA 04 3E 01 01 01 BF")
    # SetEndEffectorGripper(enable=1, grip=0), queued: 256 - (0x3F + 3 + 1) = 0xBD
    assert cmd.gripper_request(False, queued=True).to_bytes() == h("AA AA 04 3F 03 01 00 BD")
    # SetCPCmd relative (1.0, -2.0, 0.5) at 100 mm/s:
    # 1.0f = 3F800000, -2.0f = C0000000, 0.5f = 3F000000, 100.0f = 42C80000 (little-endian on
    # the wire); sum = 0x5B + 3 + 0x80 + 0x3F + 0xC0 + 0x3F + 0xC8 + 0x42 = 806 -> 256 - 38 = 0xDA
    assert cmd.cp_cmd_request(1.0, -2.0, 0.5, 100.0).to_bytes() == h(
        "AA AA 13 5B 03 00 00 00 80 3F 00 00 00 C0 00 00 00 3F 00 00 C8 42 DA"
    )
    # SetCPParams(planAcc 1000, junctionVel 100, acc 1000, realTimeTrack 0):
    # 1000.0f = 447A0000; sum = 0x5A + 1 + 2 * (0x7A + 0x44) + 0xC8 + 0x42 = 737 -> 0x1F
    assert cmd.cp_params_request(CPParams(1000.0, 100.0, 1000.0, False)).to_bytes() == h(
        "AA AA 0F 5A 01 00 00 7A 44 00 00 C8 42 00 00 7A 44 00 1F"
    )
    assert cmd.get_pose_request().to_bytes() == h("AA AA 02 0A 00 F6")
    assert cmd.queue_force_stop_request().to_bytes() == h("AA AA 02 F2 01 0D")


def test_checksum_is_twos_complement_of_payload_sum() -> None:
    for payload in (b"\x0a\x00", b"\xff\xff\xff", bytes(range(40))):
        assert (sum(payload) + checksum(payload)) % 256 == 0
    assert checksum(b"\x00\x00") == 0  # (256 - 0) % 256


def test_encode_rejects_bad_arguments_by_name() -> None:
    with pytest.raises(ValueError, match="command id"):
        encode(256)
    with pytest.raises(ValueError, match="params"):
        encode(10, bytes(168))
    with pytest.raises(ValueError, match="non-finite"):
        cmd.cp_cmd_request(float("nan"), 0.0, 0.0, 10.0)
    with pytest.raises(ValueError, match="non-finite"):
        cmd.cp_cmd_request(0.0, 0.0, 0.0, float("inf"))


# ---------------------------------------------------------------------------------------------
# decode


def test_decode_get_pose_answer_hand_computed() -> None:
    # x 200.0 (43480000), y -50.0 (C2480000), z 10.0 (41200000), r 0, j 0, 45.0 (42340000),
    # 90.0 (42B40000), 0. sum = 0x0A + 0x48+0x43 + 0x48+0xC2 + 0x20+0x41 + 0x34+0x42 + 0xB4+0x42
    # = 876 -> 256 - 108 = 0x94
    wire = h(
        "AA AA 22 0A 00"
        " 00 00 48 43  00 00 48 C2  00 00 20 41  00 00 00 00"
        " 00 00 00 00  00 00 34 42  00 00 B4 42  00 00 00 00  94"
    )
    frame = decode(wire)
    assert frame == Frame(10, 0, wire[5:-1])
    assert not frame.write and not frame.queued
    pose = cmd.decode_pose(frame.params)
    assert (pose.x_mm, pose.y_mm, pose.z_mm, pose.r_deg) == (200.0, -50.0, 10.0, 0.0)
    assert pose.joints_deg == (0.0, 45.0, 90.0, 0.0)
    assert frame.to_bytes() == wire


def test_decode_queued_index_answer() -> None:
    # answer to SetCPCmd: index 7 as uint64; 256 - (0x5B + 3 + 7) = 0x9B
    frame = decode(h("AA AA 0A 5B 03 07 00 00 00 00 00 00 00 9B"))
    assert frame.write and frame.queued
    assert cmd.decode_index(frame.params) == 7


def test_decode_alarm_bits() -> None:
    block = h("00 00 04 00 00 00 00 00 00 00 01 00 00 00 00 00")  # bits 18 and 80
    codes = cmd.decode_alarms(block)
    assert codes == {Alarm.PLAN_INV_LIMIT, Alarm.LOSE_STEP_AXIS1}
    assert cmd.encode_alarms(codes) == block
    text = describe_alarms(codes)
    assert "PLAN_INV_LIMIT (0x12" in text and "LOSE_STEP_AXIS1 (0x50" in text
    assert "workspace" in text and "lost steps" in text


def test_param_layout_round_trips() -> None:
    p = CPParams(250.0, 50.0, 8.0, True)
    assert cmd.decode_cp_params(cmd.encode_cp_params(p)) == p
    request = cmd.cp_cmd_request(5.0, 6.0, 7.0, 8.0, mode=CPMode.ABSOLUTE)
    mode, x, y, z, v = cmd.decode_cp_cmd(request.params)
    assert (mode, x, y, z, v) == (CPMode.ABSOLUTE, 5.0, 6.0, 7.0, 8.0)
    assert cmd.decode_left_space(struct.pack("<I", 31)) == 31
    assert cmd.decode_end_effector(b"\x01\x00") == (True, False)
    with pytest.raises(FrameError, match="GetPose has 12 param bytes, expected 32"):
        cmd.decode_pose(bytes(12))


def test_decode_rejects_partial_frames() -> None:
    good = encode(10)
    for n in range(1, len(good)):
        with pytest.raises(IncompleteFrameError, match="partial"):
            decode(good[:n])
    with pytest.raises(IncompleteFrameError, match="5 of 6 bytes"):
        decode(good[:5])


def test_decode_rejects_corrupt_frames() -> None:
    with pytest.raises(ChecksumError, match="checksum 0xF5, expected 0xF6"):
        decode(h("AA AA 02 0A 00 F5"))
    with pytest.raises(ChecksumError):
        decode(h("AA AA 02 0B 00 F6"))  # a flipped id bit
    with pytest.raises(FrameError, match="header"):
        decode(h("AB AA 02 0A 00 F6"))
    with pytest.raises(FrameError, match="length byte 1"):
        decode(h("AA AA 01 0A F6"))
    with pytest.raises(FrameError, match="trailing"):
        decode(encode(10) + b"\x00")


# ---------------------------------------------------------------------------------------------
# stream parser


def test_parser_reassembles_byte_by_byte() -> None:
    stream = encode(10) + cmd.cp_cmd_request(1.0, 2.0, 3.0, 40.0).to_bytes()
    parser = FrameParser()
    got: list[Frame] = []
    for i in range(len(stream)):
        got += parser.feed(stream[i : i + 1])
        if i == 5:
            assert [f.cmd_id for f in got] == [10]
    assert [f.cmd_id for f in got] == [10, 91]
    assert parser.pending == 0 and parser.discarded_bytes == 0


def test_parser_skips_garbage_and_corrupt_frames() -> None:
    parser = FrameParser()
    corrupt = bytearray(encode(246))
    corrupt[-1] ^= 0xFF
    frames = parser.feed(h("00 FF 13 AA") + bytes(corrupt) + encode(10) + h("55"))
    assert [f.cmd_id for f in frames] == [10]
    assert isinstance(parser.errors[-1], ChecksumError)
    assert parser.discarded_bytes == 4 + len(corrupt) + 1


def test_parser_resyncs_after_false_header() -> None:
    parser = FrameParser()
    # AA AA AA: the first AA is garbage
    assert [f.cmd_id for f in parser.feed(h("AA") + encode(10))] == [10]
    # a false header claiming 48 bytes hides a real frame until the partial is abandoned
    assert parser.feed(h("AA AA 30 01") + encode(247)) == []
    assert [f.cmd_id for f in parser.skip_partial()] == [247]
    # payload bytes that look like headers are fine inside a frame (length-delimited)
    frame = encode(10, h("AA AA AA AA"))
    assert parser.feed(frame) == [Frame(10, 0, h("AA AA AA AA"))]


def test_parser_recovers_every_frame_from_noise() -> None:
    rng = random.Random(1234)
    frames = [cmd.cp_cmd_request(rng.uniform(-5, 5), rng.uniform(-5, 5), 0.0, 50.0) for _ in range(50)]
    stream = bytearray()
    for req in frames:
        stream += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 12)))
        stream += req.to_bytes()
    parser = FrameParser()
    got: list[Frame] = []
    i = 0
    while i < len(stream):
        n = rng.randrange(1, 20)
        got += parser.feed(bytes(stream[i : i + n]))
        i += n
    got += parser.skip_partial()
    params = [f.params for f in got if f.cmd_id == 91]
    assert params == [r.params for r in frames]


# ---------------------------------------------------------------------------------------------
# properties

frames_st = st.builds(
    lambda i, p, w, q: (i, p, w, q),
    st.integers(0, 255),
    st.binary(max_size=167),
    st.booleans(),
    st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(frames_st)
def test_decode_inverts_encode(f: tuple[int, bytes, bool, bool]) -> None:
    cmd_id, params, write, queued = f
    frame = decode(encode(cmd_id, params, write=write, queued=queued))
    assert (frame.cmd_id, frame.params, frame.write, frame.queued) == f


@settings(max_examples=100, deadline=None)
@given(st.lists(frames_st, min_size=1, max_size=8), st.lists(st.integers(1, 40), min_size=1))
def test_parser_finds_every_frame_however_the_stream_is_cut(
    frames: list[tuple[int, bytes, bool, bool]], cuts: list[int]
) -> None:
    stream = b"".join(encode(i, p, write=w, queued=q) for i, p, w, q in frames)
    parser = FrameParser()
    got: list[Frame] = []
    pos, k = 0, 0
    while pos < len(stream):
        n = cuts[k % len(cuts)]
        got += parser.feed(stream[pos : pos + n])
        pos, k = pos + n, k + 1
    assert [(g.cmd_id, g.params, g.write, g.queued) for g in got] == frames
    assert parser.discarded_bytes == 0 and parser.pending == 0


def test_clear_alarms_is_id_20_with_rw_set_as_the_dll_sends_it() -> None:
    # ProtocolAlarmsState = 20; ClearAllAlarmsState sends it with rw = 1, no params
    assert cmd.clear_alarms_request().to_bytes().hex(" ") == "aa aa 02 14 01 eb"
    assert cmd.get_alarms_request().to_bytes().hex(" ") == "aa aa 02 14 00 ec"


def test_ptp_layouts_match_the_dll_structs() -> None:
    # PTPCmd: uint8 ptpMode; float x, y, z, r (17 bytes, packed)
    req = cmd.ptp_cmd_request(cmd.PTPCmd(cmd.PTPMode.MOVL_XYZ, 200.0, -10.0, 30.0, 5.0))
    assert req.cmd_id == 84 and req.write and req.queued
    assert req.params == bytes([2]) + struct.pack("<4f", 200.0, -10.0, 30.0, 5.0)
    assert cmd.decode_ptp_cmd(req.params) == cmd.PTPCmd(cmd.PTPMode.MOVL_XYZ, 200.0, -10.0, 30.0, 5.0)
    with pytest.raises(FrameError, match="ptpMode 10"):
        cmd.decode_ptp_cmd(bytes([10]) + bytes(16))
    with pytest.raises(ValueError, match="non-finite"):
        cmd.ptp_cmd_request(cmd.PTPCmd(cmd.PTPMode.MOVJ_XYZ, float("nan"), 0.0, 0.0, 0.0))
    coord = cmd.PTPCoordinateParams(100.0, 50.0, 300.0, 60.0)
    assert cmd.encode_ptp_coordinate_params(coord) == struct.pack("<4f", 100.0, 50.0, 300.0, 60.0)
    assert cmd.decode_ptp_coordinate_params(cmd.encode_ptp_coordinate_params(coord)) == coord
    joint = cmd.PTPJointParams((1.0, 2.0, 3.0, 4.0), (5.0, 6.0, 7.0, 8.0))
    assert cmd.encode_ptp_joint_params(joint) == struct.pack("<8f", *range(1, 9))
    assert cmd.decode_ptp_joint_params(cmd.encode_ptp_joint_params(joint)) == joint
    assert cmd.encode_ptp_jump_params(cmd.PTPJumpParams(20.0, 80.0)) == struct.pack("<2f", 20.0, 80.0)
    assert cmd.encode_ptp_common_params(cmd.PTPCommonParams(50.0, 25.0)) == struct.pack("<2f", 50.0, 25.0)
    assert [int(m) for m in cmd.PTPMode] == list(range(10))
    assert cmd.decode_home_params(cmd.encode_home_params(1.0, 2.0, 3.0, 4.0)) == (1.0, 2.0, 3.0, 4.0)
