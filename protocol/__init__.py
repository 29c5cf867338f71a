"""The study engine: the protocol file (stages, blocks, counterbalancing), each subject's plan of
episode slots, the crash-safe engine that walks it (checkpoints, labelling, policy-zero and own
policies), and whole simulated studies."""

from tahsc.protocol.engine import EngineError, EpisodeRecord, SubjectEngine, simulator_label
from tahsc.protocol.engine_state import EngineState
from tahsc.protocol.participant import Participant, SimulatedParticipant
from tahsc.protocol.plan import Slot, plan_slots, subject_plan
from tahsc.protocol.schema import Protocol, ProtocolError, load_protocol, parse_protocol, shipped_protocol
from tahsc.protocol.study import create_simulated_study, run_simulated_study

__all__ = [
    "EngineError",
    "EngineState",
    "EpisodeRecord",
    "Participant",
    "Protocol",
    "ProtocolError",
    "SimulatedParticipant",
    "Slot",
    "SubjectEngine",
    "create_simulated_study",
    "load_protocol",
    "parse_protocol",
    "plan_slots",
    "run_simulated_study",
    "shipped_protocol",
    "simulator_label",
    "subject_plan",
]
