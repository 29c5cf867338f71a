"""The report's methods section as plain-text paragraphs: the protocol (its TOML, or its text
or dict), the design as the data show it, and the statistical rules (docs/analysis.md says the
same)."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from tahsc.analysis.design import PAPER_CONTRAST, TEST_STAGES, Contrast, cell_label
from tahsc.analysis.rules import StatsRules
from tahsc.analysis.sensitivity import detectable_dz, significant_dz
from tahsc.vocabulary import Outcome

SIM_FORCE_UNIT = "simulator force units"
"""The unit of forces in a simulated study: the simulator's force scale, not newtons."""


def force_unit(rig: str | None) -> str:
    """``"N"`` at a rig (or when unknown), `SIM_FORCE_UNIT` for the simulator (``"sim"``)."""
    return SIM_FORCE_UNIT if str(rig or "").strip().lower() in ("sim", "simulator", "simulated") else "N"


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def _toml_lines(table: Mapping[str, Any], prefix: str = "") -> list[str]:
    lines = [f"{k} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, Mapping)]
    for key, value in table.items():
        if isinstance(value, Mapping):
            name = f"{prefix}.{key}" if prefix else str(key)
            lines += ["", f"[{name}]", *_toml_lines(value, name)]
    return lines


def protocol_toml(protocol: str | Mapping[str, Any] | None) -> str | None:
    """The protocol as TOML for a code block: the text itself when it is TOML (a protocol file),
    a dict written as TOML; None for free text (shown as paragraphs) or no protocol."""
    if protocol is None:
        return None
    if isinstance(protocol, str):
        try:
            parsed = tomllib.loads(protocol)
        except tomllib.TOMLDecodeError:
            return None
        return protocol.strip("\n") if parsed else None
    return "\n".join(_toml_lines(protocol)).strip("\n")


def _flatten(value: object, prefix: str = "") -> list[str]:
    if isinstance(value, Mapping):
        lines: list[str] = []
        for key, item in value.items():
            name = str(key).replace("_", " ")
            if isinstance(item, Mapping):
                lines += _flatten(item, f"{prefix}{name}: ")
            else:
                lines += _flatten(item, f"{prefix}{name}")
        return lines
    if isinstance(value, (list, tuple)):
        return [f"{prefix}: {', '.join(map(str, value))}"]
    return [f"{prefix}: {value}"]


def describe_protocol(protocol: str | Mapping[str, Any] | None) -> list[str]:
    """Paragraphs describing the protocol: the text as given (split on blank lines), or one line
    per (nested) key of a dict, e.g. ``{"pre": {"epochs_per_condition": 5}}`` ->
    ``"pre: epochs per condition: 5"``."""
    if protocol is None:
        return [
            "The protocol followed the paper's four stages per subject: familiarization "
            "(teleoperation without assistance), pre-training tests (without assistance and "
            "with policy-zero, the generic policy trained by Subject 0), policy training (the "
            "subject trains a personal policy with Algorithm 1, with a testing epoch after "
            "every five training epochs) and post-training tests (the pre-training structure "
            "with the subject's own policy in place of policy-zero). One epoch is two "
            "episodes, one in each direction."
        ]
    if isinstance(protocol, str):
        return [p.strip() for p in protocol.split("\n\n") if p.strip()]
    return ["Protocol settings: " + "; ".join(_flatten(protocol)) + "."]


def describe_design(epochs: pd.DataFrame, episodes: pd.DataFrame | None = None) -> list[str]:
    """What the data contain: subjects, epochs per cell, failed episodes, incomplete epochs."""
    if epochs is None or len(epochs) == 0:
        return ["No analysable epochs were recorded."]
    subjects = sorted(epochs["subject"].unique())
    text = [
        f"{len(subjects)} subject{'s' if len(subjects) != 1 else ''} "
        f"({', '.join(subjects)}) contributed {len(epochs)} epochs."
    ]
    tested = set(epochs.loc[epochs["stage"].isin(TEST_STAGES), "subject"])
    untested = [s for s in subjects if s not in tested]
    if untested and tested:
        text.append(
            f"{', '.join(untested)} took no pre- or post-training tests (by design: "
            "Subject 0 trains policy-zero) and is in no test; "
            f"{len(tested)} subject{'s' if len(tested) != 1 else ''} are in the tests."
        )
    cells = []
    for (stage, condition, phase), group in epochs.groupby(["stage", "condition", "phase"], sort=False):
        per_subject = group.groupby("subject").size()
        lo, hi = int(per_subject.min()), int(per_subject.max())
        span = f"{lo}" if lo == hi else f"{lo}-{hi}"
        cells.append(
            f"{cell_label((stage, condition))} ({phase}): {span} epochs per subject "
            f"in {len(per_subject)} subject{'s' if len(per_subject) != 1 else ''}"
        )
    text.append("Epochs per cell: " + "; ".join(cells) + ".")
    if episodes is not None and len(episodes):
        failed = int((episodes["outcome"] == Outcome.FAILED).sum())
        timeouts = int(episodes.get("timeout", pd.Series(False)).astype(bool).sum())
        text.append(
            f"Of {len(episodes)} recorded episodes, {failed} failed "
            f"({failed / len(episodes):.1%}; repeated by the protocol and excluded) and "
            f"{timeouts} hit the time limit (kept, counted as unsuccessful)."
        )
    incomplete = int((~epochs["complete"].astype(bool)).sum()) if "complete" in epochs else 0
    if incomplete:
        text.append(
            f"{incomplete} epochs lack an episode in one direction; their time per epoch "
            "is not defined and they are left out of the time analyses."
        )
    return text


def describe_statistics(
    rules: StatsRules,
    primary: Contrast | None = None,
    *,
    n_subjects: int | None = None,
    declared: bool = False,
    force: str = "N",
) -> list[str]:
    """The analysis plan in words (what `analysis.stats.stats_table` does; docs/analysis.md).

    primary: the study's primary contrast; declared: whether the protocol named it.
    n_subjects: subjects in the tests, for the sensitivity statement. force: the force unit.
    """
    ci = f"{rules.ci_level:.0%}"
    alpha = f"{rules.alpha:g}".lstrip("0")
    out = [
        "Measures per epoch: time per epoch (sum of the two episodes' durations, non-failed "
        "episodes only), mean haptic tip speed, mean assistive force magnitude "
        f"({force}; the paper's three), and, from the samples, path efficiency, smoothness "
        "(SPARC, log dimensionless jerk) and user-assistance agreement (mean angle between "
        "force and velocity; share of time the force opposes the motion); success rate per "
        "epoch."
        + (" Forces of a simulated study are in the simulator's force units, not newtons." if force != "N" else ""),
        "Time is analysed on the log scale in every test, model and figure (completion times "
        "are right-skewed and effects on them multiplicative): a subject's value per cell is "
        "the mean of its log epoch times (the log of the geometric mean), differences are "
        "reported back-transformed as the ratio of geometric means a / b with its CI (0.90 = "
        "10% faster), and figures show geometric means on log axes. The other measures are "
        "analysed in their units.",
    ]
    if primary is not None:
        how = (
            "named by the protocol's [analysis] primary"
            if declared
            else "the default: own policy vs policy-zero in the post-test when the post-test "
            "holds policy-zero, else own policy vs no assistance in the post-test"
        )
        out.append(
            f"Primary test (pre-specified, {how}): {cell_label(primary.a)} vs "
            f"{cell_label(primary.b)} ({primary.name}), the paired t test across subjects on "
            f"log time per epoch (N >= {rules.min_n_paired_t}), two-sided at alpha = {alpha}, "
            f"with d_z and its {ci} noncentral-t CI and the ratio of geometric means with its "
            f"{ci} CI. It is a family of its own (no adjustment). The paper's contrast, "
            f"{cell_label(PAPER_CONTRAST.a)} vs {cell_label(PAPER_CONTRAST.b)}, mixes the "
            "policy with practice and stage and is secondary."
        )
    out += [
        f"Secondary tests across subjects, each subject's mean per cell being one observation: "
        f"paired t tests (N >= {rules.min_n_paired_t}) with d_z, its noncentral-t {ci} CI and "
        f"the {ci} CI of the difference (of the ratio for time); exact Wilcoxon signed-rank "
        f"tests (on log values for time) only for N >= {rules.min_n_wilcoxon} non-zero "
        f"differences (the smallest exact two-sided p is 2/2^N, .0625 at N = 5; with tied "
        f"differences an exact permutation p). Holm's correction runs within each named "
        f"family: secondary | measure | group | test, across the planned contrasts other than "
        f"the primary test.",
        f"Models (family model | measure | group | model): a 2 x 2 repeated-measures ANOVA "
        f"(stage x assistance; assisted = policy-zero before training, own policy after) on the "
        f"subjects' cell means for N >= {rules.min_n_anova} subjects with all four cells (df = "
        f"1 and N - 1, so 1 and 2 at N = 3), and a one-way repeated-measures ANOVA over the "
        f"post-test conditions when the post-test holds three or more (df = k - 1 and "
        f"(k - 1)(N - 1)); a linear mixed model (REML) on the log duration of every analysed "
        f"test-stage episode with condition, stage, practice (the episode's index within its "
        f"session), block order (the block's position within its stage) and direction as "
        f"fixed effects and a random intercept per subject (plus a random slope of assistance "
        f"from N >= {rules.min_n_slope}), for N >= {rules.min_n_mixed} subjects; its rows "
        f"state the random structure, whether it converged, and terms the design confounds "
        f"(left out). Below N = {rules.min_n_mixed_stable} its between-subject variance rests "
        f"on few subjects: read it as descriptive.",
        "Order checks (time, log scale): per test stage, the period effect (last vs first "
        "block, paired t over subjects; with counterbalanced conditions this is the practice "
        "drift between block positions) and, for two-block stages with each order given to at "
        "least two subjects, Grizzle's carryover test (Student t of the subjects' block totals "
        "between the two orders; low power: a null result does not rule carryover out).",
        f"Within each subject (family descriptive | measure | subject | test), epochs are the "
        f"observations: Student's t test (pooled SD; on log time) with the difference in the "
        f"measure's unit (for time the ratio of geometric means) and its {ci} CI, and an exact "
        f"Mann-Whitney U test with its rank-biserial r where its smallest attainable two-sided "
        f"p is below {alpha} (with ties: an exact permutation p, or the tie-corrected normal "
        f"approximation beyond {rules.n_permutations} arrangements). These rows describe one "
        f"subject's epochs, not independent people: the epochs of a cell are one block, so a "
        f"within-subject difference mixes the condition with the block's position (practice); "
        f"practice is estimated across subjects by the mixed model and the order checks.",
        "No standardized effect size (d or g) is reported within a subject. A standardized "
        "mean difference is in units of the spread of people; within one subject the only "
        "unit is that subject's epoch-to-epoch SD under one policy, which for measures the "
        "policy nearly determines (mean force, smoothness, force-velocity angle) is close to "
        "zero and makes d arbitrarily large. Such a within-case d is not on the scale of a "
        "between-group d (Busk & Serlin, 1992; Hedges, Pustejovsky & Shadish, 2012); d_z is "
        "reported across subjects, where its unit is the variation between people.",
        f"Confidence intervals of d_z come from the noncentral t distribution (test "
        f"inversion), so an interval excludes 0 exactly when the paired t test next to it has "
        f"p < {alpha}; no bootstrap is used (a bootstrap of a standardized difference is not "
        f"valid with 3-12 observations). A test the data cannot support is reported as 'not "
        f"enough data' rather than run.",
    ]
    if n_subjects is not None and n_subjects >= 2:
        out.append(
            f"Sensitivity: with N = {n_subjects} subjects, a two-sided paired t test at alpha "
            f"= {alpha} detects a true |d_z| >= "
            f"{detectable_dz(n_subjects, alpha=rules.alpha):.2f} with 80% power (statsmodels "
            f"TTestPower), and no sample with |d_z| < "
            f"{significant_dz(n_subjects, alpha=rules.alpha):.2f} can reach p < {alpha}: a "
            "non-significant result at this N does not show that there is no effect."
        )
    return out


def data_warnings(epochs: pd.DataFrame, contrasts_cells: list[tuple[str, str]]) -> list[str]:
    """Thin-data remarks: subjects missing a design cell, cells with a single epoch, measures
    with zero variance."""
    out: list[str] = []
    if epochs is None or len(epochs) == 0:
        return ["No epochs: nothing could be analysed."]
    # a subject without any test-stage epoch (Subject 0, who trains policy-zero) is not part of
    # the tests by design: no remark about their missing cells
    subjects = sorted(epochs.loc[epochs["stage"].isin(TEST_STAGES), "subject"].unique())
    present = set(zip(epochs["subject"], epochs["stage"], epochs["condition"]))
    for cell in contrasts_cells:
        missing = [s for s in subjects if (s, *cell) not in present]
        if missing:
            out.append(f"No epochs in {cell_label(cell)} for {', '.join(missing)}.")
    counts = epochs[epochs["stage"].isin(["pre", "post"])].groupby(["subject", "stage", "condition"]).size()
    single = [f"{s} ({cell_label((st, c))})" for (s, st, c), n in counts.items() if n == 1]
    if single:
        out.append("Only one epoch in: " + ", ".join(single) + ".")
    times = epochs["time_per_epoch_s"].dropna() if "time_per_epoch_s" in epochs else []
    if len(times) > 1 and np.ptp(times) == 0:
        out.append("All epoch times are equal: time tests are not defined.")
    if len(subjects) == 1:
        out.append("One subject only: no across-subject test can be run.")
    if not subjects:
        out.append("No pre- or post-training test epochs: no test can be run.")
    return out
