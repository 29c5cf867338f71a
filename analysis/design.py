"""The study design in the analysis' vocabulary: stages, conditions, cells, measures and the
planned contrasts.

A *cell* is one (stage, condition) pair, e.g. ``("post", "own")``, written ``post:own``. Every
comparison in `analysis.stats` is a contrast between two cells, ``a vs b``, with the difference
taken as ``a - b`` (``a`` is the more-assisted or later cell).
"""

from __future__ import annotations

from dataclasses import dataclass

STAGES: tuple[str, ...] = ("familiarization", "pre", "training", "post")
"""Protocol stages in the order a subject goes through them (docs/decisions.md, "Stages of a study")."""
TEST_STAGES: tuple[str, ...] = ("pre", "post")
"""The stages whose epochs the contrasts compare."""
CONDITIONS: tuple[str, ...] = ("none", "policy-zero", "own")
"""Assistance conditions, least to most personal."""

STAGE_LABELS: dict[str, str] = {
    "familiarization": "familiarization",
    "pre": "pre-training",
    "training": "training",
    "post": "post-training",
}
CONDITION_LABELS: dict[str, str] = {
    "none": "no assistance",
    "policy-zero": "policy-zero",
    "own": "own policy",
}

Cell = tuple[str, str]
"""(stage, condition)."""


def cell_name(cell: Cell) -> str:
    """``("post", "own") -> "post:own"``."""
    return f"{cell[0]}:{cell[1]}"


def cell_label(cell: Cell) -> str:
    """``("post", "own") -> "post-training, own policy"``."""
    return f"{STAGE_LABELS.get(cell[0], cell[0])}, {CONDITION_LABELS.get(cell[1], cell[1])}"


@dataclass(frozen=True)
class Measure:
    """One dependent variable of the study."""

    name: str
    """Column name in the epochs table (or in the questionnaires table)."""
    label: str
    """Human-readable name for tables and figures."""
    unit: str
    """Unit of the column ('' when dimensionless)."""
    log: bool = False
    """Every test, model and figure uses log values (completion times are right-skewed and
    effects on them multiplicative); differences are reported as ratios of geometric means
    (docs/analysis.md, "One scale for time")."""
    assisted_only: bool = False
    """Only defined when a force is rendered: contrasts with a 'none' cell are skipped."""
    within: bool = True
    """Tested within each subject at epoch level (False: only across subjects)."""
    source: str = "epochs"
    """'epochs' or 'questionnaires'."""
    decimals: int = 2
    """Decimals when the value is printed."""

    @property
    def label_with_unit(self) -> str:
        return f"{self.label} ({self.unit})" if self.unit else self.label


TIME = Measure("time_per_epoch_s", "Time per epoch", "s", log=True)
SPEED = Measure("mean_speed_mm_s", "Mean speed", "mm/s", decimals=1)
FORCE = Measure("mean_force_n", "Mean force", "N", assisted_only=True, decimals=3)
PATH_EFFICIENCY = Measure("path_efficiency", "Path efficiency", "", decimals=3)
SPARC = Measure("sparc", "SPARC", "", decimals=3)
LDLJ = Measure("ldlj", "Log dimensionless jerk", "", decimals=2)
OPPOSING = Measure("opposing_share", "Share of time the force opposes the motion", "", assisted_only=True, decimals=3)
ANGLE = Measure("force_velocity_angle_deg", "Force-velocity angle", "deg", assisted_only=True, decimals=1)
SUCCESS = Measure("success_rate", "Success rate", "", within=False, decimals=2)
RAW_TLX = Measure("raw_tlx", "Raw NASA-TLX", "0-100", within=False, source="questionnaires", decimals=1)

PRIMARY_MEASURES: tuple[Measure, ...] = (TIME, SPEED, FORCE)
"""The paper's three measures (figure "Results for the different subjects")."""
SAMPLE_MEASURES: tuple[Measure, ...] = (PATH_EFFICIENCY, SPARC, LDLJ, ANGLE, OPPOSING)
"""Measures that need the samples table."""
MEASURES: dict[str, Measure] = {m.name: m for m in (*PRIMARY_MEASURES, *SAMPLE_MEASURES, SUCCESS, RAW_TLX)}


@dataclass(frozen=True)
class Contrast:
    """A planned comparison of two cells; the difference is ``a - b``."""

    a: Cell
    b: Cell
    role: str
    """'primary', 'paper' or 'secondary'."""
    description: str

    @property
    def name(self) -> str:
        return f"{cell_name(self.a)} vs {cell_name(self.b)}"

    @property
    def involves_none(self) -> bool:
        return self.a[1] == "none" or self.b[1] == "none"


PLANNED_CONTRASTS: tuple[Contrast, ...] = (
    Contrast(("post", "own"), ("post", "none"), "secondary", "post-training: own policy vs no assistance"),
    Contrast(
        ("post", "own"),
        ("pre", "policy-zero"),
        "paper",
        "own policy (post-training) vs policy-zero (pre-training), the paper's contrast",
    ),
    Contrast(
        ("post", "own"),
        ("post", "policy-zero"),
        "secondary",
        "post-training: own policy vs policy-zero (personal vs generic assistance)",
    ),
    Contrast(
        ("pre", "policy-zero"),
        ("pre", "none"),
        "secondary",
        "pre-training: policy-zero vs no assistance (generic assistance)",
    ),
    Contrast(("post", "policy-zero"), ("post", "none"), "secondary", "post-training: policy-zero vs no assistance"),
    Contrast(
        ("post", "none"),
        ("pre", "none"),
        "secondary",
        "no assistance: post- vs pre-training (the subjects learn the task)",
    ),
    Contrast(("post", "policy-zero"), ("pre", "policy-zero"), "secondary", "policy-zero: post- vs pre-training"),
)
"""Contrasts whose two cells never occur in the data are not part of that study's design and are
dropped; where the cells exist but a subject lacks one, the table says "not enough data". The
roles here are the defaults; the study's primary contrast (`analysis.primary.resolve_primary`)
gets the role ``primary``."""
PRIMARY_CONTRAST: Contrast = PLANNED_CONTRASTS[0]
"""The default primary contrast when the post-test has no policy-zero block (the paper's design)."""
PAPER_CONTRAST: Contrast = PLANNED_CONTRASTS[1]
PERSONALIZATION_CONTRAST: Contrast = PLANNED_CONTRASTS[2]
"""The default primary contrast when the post-test holds policy-zero: personal vs generic
assistance at the same stage (unconfounded by practice)."""
