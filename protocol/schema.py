"""The protocol file: a TOML description of a study's stages and blocks, parsed with tomllib and
validated with pydantic. Every error names the file, the field (dotted path) and the problem:

    quick.toml: stages[2].blocks[0].epochs: must be >= 1, got 0

    protocol = load_protocol("protocol/protocols/paper.toml")
    protocol = load_protocol(shipped_protocol("quick"))
"""

from __future__ import annotations

import hashlib
import tomllib
import typing
from dataclasses import fields, is_dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError
from pydantic_core import ErrorDetails

from tahsc.controller.training import TrainConfig
from tahsc.rig.sim import SimConfig
from tahsc.subjects import SUBJECT_CODE_RULE, validate_subject_code
from tahsc.vocabulary import TaskSource

FORMAT: Final = "tahsc-protocol/1"
CONDITIONS = ("none", "policy-zero", "own")
TEST_STAGES = ("pre", "post")
STAGE_ORDER = ("pre", "training", "post")
TRAIT_FIELDS = ("k_u", "k_s", "tremor_mm_s")
"""SimConfig fields that are simulated subjects' traits (rig.simulated_subject), not settings."""
PROTOCOL_OWNED = ("epochs", "test_every", "calibration_episodes", "task_source")
"""TrainConfig fields the protocol sets from its blocks, familiarization and [task] table, never as
overrides."""
TASK_SOURCES: tuple[str, ...] = tuple(s.value for s in TaskSource)
"""The `[task] source` values (`tahsc.vocabulary.TaskSource`); `Task.source` accepts exactly these."""


class ProtocolError(ValueError):
    """A protocol file that cannot be read or does not describe a valid study."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Familiarization(_Strict):
    """Stage 1: the subject teleoperates without assistance while the system is explained."""

    epochs: int = Field(default=2, ge=0)
    """Unassisted epochs recorded (stage `familiarization`, condition `none`, phase `test`)."""
    demos_per_direction: int = Field(default=10, ge=1)
    """Demonstrations recorded per direction (the simulator's demo format, under the data dir)."""
    calibration_episodes: int = Field(default=4, ge=1)
    """Episodes with random forces that calibrate the subject's reward threshold x."""


class Block(_Strict):
    """A run of epochs under one condition."""

    condition: Literal["none", "policy-zero", "own"]
    """`none` (no assistance), `policy-zero` (Subject 0's policy), `own` (the subject's own)."""
    epochs: int = Field(ge=1)
    """Epochs in the block (one epoch = two episodes, one per direction)."""
    train: bool = False
    """Algorithm 1 (exploration + learning); only in the training stage, with condition `own`."""
    test_every: int = Field(default=0, ge=0)
    """In a training block: a testing epoch after every this many training epochs (0 = none)."""
    init: Literal["scratch", "policy-zero"] = "scratch"
    """In a training block: a new policy (`scratch`, the paper) or fine-tune policy-zero's actor."""


class Stage(_Strict):
    """Stages 2-4: `pre` (pre-training tests), `training` (policy training), `post`."""

    name: Literal["pre", "training", "post"]
    order: Literal["fixed", "counterbalanced"] = "fixed"
    """Order of the blocks: as written, or counterbalanced across subjects (a balanced Latin square
    row per subject index, the same row in every counterbalanced stage of a subject)."""
    blocks: list[Block] = Field(min_length=1)


class PolicyZero(_Strict):
    """Who trains policy-zero: that subject runs familiarization and the training stage only."""

    subject: str = "S00"
    seeds: int = Field(default=1, ge=1, le=64)
    """Policy-zero candidates Subject 0 trains: K independent training runs (each the protocol's
    whole training stage, from the same state after familiarization, with its own controller
    seed); every other subject gets one of them, drawn from the study seed and the subject index
    (recorded). 1 = one policy-zero, the paper. K > 1 needs a simulated Subject 0."""


class Simulation(_Strict):
    """Settings of simulated subjects (ignored at the real rig)."""

    duration_scale: float = Field(default=1.0, gt=0.0, le=4.0)
    """Multiplies every simulated subject's demonstration duration (< 1: faster subjects, shorter
    episodes; tests use it to run quickly)."""
    sim: dict[str, Any] = Field(default_factory=dict)
    """Overrides of rig.sim.SimConfig (not the subject traits k_u, k_s, tremor_mm_s)."""
    spread: float | None = Field(default=None, ge=0.0, le=10.0)
    """Scales every between-subject difference of the simulated population from Subject 0
    (rig.simulated_subject.Population): 0 = every subject is Subject 0's twin (the null control),
    unset = rig.simulated_subject.DEFAULT_SPREAD (1, the documented population)."""


class Analysis(_Strict):
    """What the report tests first."""

    primary: str | None = None
    """The primary contrast, by name (e.g. "post:own vs post:policy-zero"); one of the planned
    contrasts (analysis.primary.valid_primary_names()). Unset: the analysis picks it from the cells
    the data hold."""


class Task(_Strict):
    """Where the controller's task code comes from (docs/decisions.md, "Task detection")."""

    source: Literal["given", "camera"] = "given"
    """`given`: the direction itself (+1 / -1), the paper's simulator; `camera`: decoded from each
    episode's first camera frame by the frozen VGG16 task detector and the dense task head trained
    with the DDPG networks (the rig needs a camera; the simulator gets a synthetic one)."""
    detector_seed: int = Field(default=0, ge=0)
    """Camera only: seed of the VGG16's random weights when no weights file is configured
    ($TAHSC_VGG16_WEIGHTS). The same for every subject of the study, so policy-zero's features
    are the other subjects' features."""


class Protocol(_Strict):
    """A whole study protocol; see protocol/protocols/paper.toml for a commented example."""

    format: Literal["tahsc-protocol/1"] = FORMAT
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    """Default study name."""
    description: str = ""
    seed: int = Field(default=0, ge=0)
    """Study seed (subjects' traits and every per-subject seed derive from it)."""
    familiarization: Familiarization = Field(default_factory=Familiarization)
    policy_zero: PolicyZero = Field(default_factory=PolicyZero)
    simulation: Simulation = Field(default_factory=Simulation)
    task: Task = Field(default_factory=Task)
    analysis: Analysis = Field(default_factory=Analysis)
    hyperparameters: dict[str, Any] = Field(default_factory=dict)
    """Overrides of controller.training.TrainConfig: top-level fields, and [hyperparameters.ddpg],
    [hyperparameters.episode] (and [hyperparameters.episode.teleop]) tables."""
    stages: list[Stage] = Field(min_length=1)

    def stage(self, name: str) -> Stage | None:
        return next((s for s in self.stages if s.name == name), None)

    def train_config(self) -> TrainConfig:
        """TrainConfig defaults with this protocol's overrides applied (validated at load)."""
        config = _apply_overrides(TrainConfig(), self.hyperparameters, "hyperparameters")
        return _replace(
            config, calibration_episodes=self.familiarization.calibration_episodes, task_source=self.task.source
        )

    def sim_config(self) -> SimConfig:
        return _apply_overrides(SimConfig(), self.simulation.sim, "simulation.sim")


# ---- loading ---------------------------------------------------------------------------------
def shipped_protocol(name: str) -> Path:
    """Path of a protocol shipped with the package, by name: `paper`, `quick`, `quick-camera`,
    `personalization`, `personalization-quick` (docs/protocol.md)."""
    path = Path(str(resources.files("tahsc.protocol") / "protocols" / f"{name}.toml"))
    if not path.exists():
        shipped = sorted(p.stem for p in path.parent.glob("*.toml"))
        raise ProtocolError(f"no shipped protocol {name!r}; shipped: {', '.join(shipped)}")
    return path


def load_protocol(path: str | Path) -> Protocol:
    """Read and validate a protocol file; raises ProtocolError naming file, field and problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProtocolError(f"{path}: protocol file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ProtocolError(f"{path}: cannot read the protocol file ({e})") from None
    return parse_protocol(text, path.name)


def parse_protocol(text: str, source: str = "<protocol>") -> Protocol:
    """Validate protocol TOML text; `source` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ProtocolError(f"{source}: invalid TOML: {e}") from None
    try:
        protocol = Protocol.model_validate(data)
    except ValidationError as e:
        problems = [f"{source}: {_dotted(err['loc'])}: {_problem(err)}" for err in e.errors()]
        raise ProtocolError("\n".join(problems)) from None
    problems = [f"{source}: {where}: {what}" for where, what in _semantic_problems(protocol)]
    if problems:
        raise ProtocolError("\n".join(problems))
    return protocol


def protocol_sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ---- error messages --------------------------------------------------------------------------
def _dotted(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _problem(err: ErrorDetails) -> str:
    kind, ctx, got = err["type"], err.get("ctx") or {}, err.get("input")
    if kind == "extra_forbidden":
        return "unknown field (check the spelling; see protocol/protocols/paper.toml for the fields)"
    if kind == "missing":
        return "required field is missing"
    if kind in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
        op = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<=", "less_than": "<"}[kind]
        bound = next(iter(ctx.values()))
        return f"must be {op} {bound}, got {got!r}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}, got {got!r}"
    if kind == "too_short":
        return f"needs at least {ctx.get('min_length')} entry, got {ctx.get('actual_length')}"
    if kind == "string_pattern_mismatch":
        return f"{got!r} does not match {ctx.get('pattern')}"
    if kind.endswith("_type") or kind.endswith("_parsing"):
        return f"{err['msg'].replace('Input should be', 'must be')}, got {type(got).__name__} {got!r}"
    return f"{err['msg']} (got {got!r})"


# ---- rules pydantic cannot express -----------------------------------------------------------
def _semantic_problems(p: Protocol) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    try:
        validate_subject_code(p.policy_zero.subject)
    except ValueError:
        out.append(
            (
                "policy_zero.subject",
                f"{p.policy_zero.subject!r} is not a subject code "
                f"(must match {SUBJECT_CODE_RULE}: no spaces or path characters)",
            )
        )
    names = [s.name for s in p.stages]
    for i, name in enumerate(names):
        if name in names[:i]:
            out.append((f"stages[{i}].name", f"stage {name!r} appears twice"))
    present = [n for n in STAGE_ORDER if n in names]
    if [n for n in names if n in STAGE_ORDER] != present and len(set(names)) == len(names):
        out.append(("stages", f"stages must run in the order {', '.join(STAGE_ORDER)}; got {', '.join(names)}"))
    if "training" not in names:
        out.append(("stages", "a 'training' stage is required (Subject 0 trains policy-zero in it)"))
    seen_training = False
    for i, stage in enumerate(p.stages):
        trains = 0
        for j, b in enumerate(stage.blocks):
            where = f"stages[{i}].blocks[{j}]"
            if b.train:
                trains += 1
                if stage.name != "training":
                    out.append(
                        (f"{where}.train", f"only the training stage trains; stage {stage.name!r} is a test stage")
                    )
                if b.condition != "own":
                    out.append(
                        (
                            f"{where}.condition",
                            f"a training block trains the subject's own policy: must be 'own', got {b.condition!r}",
                        )
                    )
            else:
                for field, default in (("test_every", 0), ("init", "scratch")):
                    if getattr(b, field) != default:
                        out.append((f"{where}.{field}", "only a training block (train = true) takes this field"))
            if b.condition == "own" and not b.train and not seen_training:
                out.append(
                    (
                        f"{where}.condition",
                        "'own' before the training stage: the subject has no policy of their own yet",
                    )
                )
            if b.test_every > b.epochs:
                out.append(
                    (
                        f"{where}.test_every",
                        f"must be <= epochs ({b.epochs}), got {b.test_every}; 0 = no testing epochs",
                    )
                )
        if stage.name == "training":
            seen_training = True
            if trains == 0:
                out.append((f"stages[{i}].blocks", "the training stage needs a block with train = true"))
    if p.analysis.primary is not None:
        valid = valid_primary_names()
        if p.analysis.primary not in valid:
            out.append(
                (
                    "analysis.primary",
                    f"{p.analysis.primary!r} is not a planned contrast; "
                    f"use one of: {'; '.join(repr(v) for v in valid)}",
                )
            )
        else:
            cells = {f"{s.name}:{b.condition}" for s in p.stages if s.name in TEST_STAGES for b in s.blocks}
            missing = [c for c in p.analysis.primary.split(" vs ") if c not in cells]
            if missing:
                out.append(
                    (
                        "analysis.primary",
                        f"this protocol's test stages never run "
                        f"{' or '.join(missing)}, so {p.analysis.primary!r} cannot be "
                        "tested; add that block or name another contrast",
                    )
                )
    if p.task.source == "camera":
        frames = p.familiarization.calibration_episodes + 2 * p.familiarization.epochs
        if frames < 2:
            out.append(
                (
                    "familiarization",
                    "the camera task source fixes its feature statistics "
                    "from the unassisted episodes before training (calibration episodes + 2 "
                    f"per familiarization epoch): needs at least 2, this protocol has {frames}",
                )
            )
    for where, what in _override_problems(TrainConfig(), p.hyperparameters, "hyperparameters"):
        out.append((where, what))
    for where, what in _override_problems(SimConfig(), p.simulation.sim, "simulation.sim"):
        out.append((where, what))
    return out


def valid_primary_names() -> list[str]:
    """The contrast names `[analysis] primary` may take: analysis.primary's list, or, where that
    module is absent, the planned contrasts of analysis.design. Imported here, when a protocol
    names its primary contrast, so loading a protocol does not import the analysis stack."""
    try:
        from tahsc.analysis.primary import valid_primary_names as names
    except ImportError:  # an analysis package without analysis/primary.py
        from tahsc.analysis.design import PLANNED_CONTRASTS

        return [c.name for c in PLANNED_CONTRASTS]
    return list(names())


def _override_problems(default: Any, overrides: dict[str, Any], prefix: str) -> list[tuple[str, str]]:
    """Each override must name a field of the dataclass and have that field's type."""
    out: list[tuple[str, str]] = []
    known = {f.name for f in fields(default)}
    hints = typing.get_type_hints(type(default))
    for key, value in overrides.items():
        where = f"{prefix}.{key}"
        if key not in known:
            out.append(
                (
                    where,
                    f"unknown field of {type(default).__name__} (known: "
                    f"{', '.join(sorted(known - set(PROTOCOL_OWNED)))})",
                )
            )
            continue
        if prefix == "hyperparameters" and key in PROTOCOL_OWNED:
            owner = {
                "calibration_episodes": "familiarization.calibration_episodes",
                "task_source": "the [task] table's source",
            }.get(key, f"the training block's {key}")
            out.append((where, f"set by the protocol itself ({owner}), not as an override"))
            continue
        if prefix == "simulation.sim" and key in TRAIT_FIELDS:
            out.append((where, "is a simulated subject's trait (rig.simulated_subject), not a simulator setting"))
            continue
        current = getattr(default, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                out.append(
                    (where, f"must be a table of {type(current).__name__} fields, got {type(value).__name__} {value!r}")
                )
            else:
                out += _override_problems(current, value, where)
            continue
        try:
            TypeAdapter(hints[key]).validate_python(value, strict=not isinstance(current, tuple))
        except ValidationError as e:
            out.append(
                (
                    where,
                    f"must be {_type_name(hints[key])}, got {type(value).__name__} {value!r} ({e.errors()[0]['msg']})",
                )
            )
            continue
        if isinstance(current, bool) != isinstance(value, bool):
            out.append((where, f"must be {_type_name(hints[key])}, got {type(value).__name__} {value!r}"))
    return out


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def _replace(obj: Any, **values: Any) -> Any:
    return replace(obj, **values)


def _apply_overrides(default: Any, overrides: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(type(default))
    values: dict[str, Any] = {}
    for key, value in overrides.items():
        current = getattr(default, key)
        if is_dataclass(current):
            values[key] = _apply_overrides(current, value, f"{prefix}.{key}")
        else:
            values[key] = TypeAdapter(hints[key]).validate_python(value)
    return _replace(default, **values)
