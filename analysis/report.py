"""The study report: one self-contained HTML file (figures embedded as base64 PNG), the same
content as a PDF, the figures as PNG files and the stats table as CSV.

    paths = build_report(episodes, samples, "runs/study/report")
    paths["html"], paths["pdf"], paths["stats"], paths["figures_dir"]
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import platform
import sys
import textwrap
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tahsc.analysis.apa import fmt_number, fmt_p
from tahsc.analysis.design import (
    FORCE,
    MEASURES,
    PRIMARY_MEASURES,
    RAW_TLX,
    SPEED,
    TEST_STAGES,
    TIME,
    Contrast,
    Measure,
    cell_label,
)
from tahsc.analysis.figures import (
    fig_condition_distributions,
    fig_differences,
    fig_group_cells,
    fig_learning_curves,
    fig_learning_curves_by_subject,
    fig_subject_results,
    fig_trajectory,
    figure_png,
)
from tahsc.analysis.methods import (
    data_warnings,
    describe_design,
    describe_protocol,
    describe_statistics,
    force_unit,
    protocol_toml,
)
from tahsc.analysis.metrics import episode_metrics, epoch_metrics, subject_summary
from tahsc.analysis.order import condition_orders
from tahsc.analysis.pdf import write_pdf
from tahsc.analysis.primary import cells_of, primary_from_protocol, resolve_primary
from tahsc.analysis.rules import NOT_ENOUGH, StatsRules
from tahsc.analysis.sensitivity import sensitivity_statement
from tahsc.analysis.stats import design_contrasts, stats_table

PACKAGES = ("numpy", "pandas", "scipy", "statsmodels", "matplotlib", "tahsc")


def collect_software_versions() -> dict[str, str]:
    """Python, the platform and the analysis' packages with their installed versions."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# ---------------------------------------------------------------------------------------------
# content (shared by the HTML and the PDF)


def headline(
    table: pd.DataFrame, measures: list[Measure], rules: StatsRules, primary: Contrast | None = None
) -> list[str]:
    """The primary test first (its own family), then one sentence per measure for the paper's
    contrast (across subjects), and how many subjects' epochs show the primary effect."""
    lines: list[str] = []
    if table.empty:
        return ["No test could be run on these data."]
    first = table[table["family"].str.startswith("primary")]
    if len(first):
        row = first.iloc[0]
        lines.append(
            f"Primary test ({row['contrast']}, {row['measure_label'].lower()}, "
            f"{row['test']}, N = {int(row['n'])}, a family of its own): {row['apa']}."
        )
    for measure in measures:
        rows = table[
            (table["measure"] == measure.name)
            & (table["level"] == "group")
            & table["role"].isin(["primary", "paper"])
            & table["test"].str.startswith("paired t")
            & ~table["family"].str.startswith("primary")
        ]
        for _, row in rows.iterrows():
            result = row["apa"]
            if np.isfinite(row["p_adj"]):
                result += f", Holm {fmt_p(row['p_adj'], 'p')}"
            wil = table[
                (table["measure"] == measure.name)
                & (table["level"] == "group")
                & (table["contrast"] == row["contrast"])
                & table["test"].str.startswith("Wilcoxon")
            ]
            if len(wil):
                result += f"; Wilcoxon: {wil.iloc[0]['apa']}"
            lines.append(
                f"{measure.label} ({row['role']} contrast, {row['contrast']}, "
                f"{row['family'].split(' | ')[0]}): {result}."
            )
        within = table[
            (table["measure"] == measure.name)
            & (table["level"] == "subject")
            & (table["role"] == "primary")
            & table["test"].str.startswith("Student")
        ]
        ran = within[np.isfinite(within["p"].astype(float))]
        if len(within):
            significant = ran[(ran["p_adj"] < rules.alpha)]
            no_change = 1.0 if measure.log else 0.0
            lower = int((significant["estimate"] < no_change).sum())
            higher = int((significant["estimate"] > no_change).sum())
            alpha = fmt_number(rules.alpha, 2, leading_zero=False)
            lines.append(
                f"{measure.label}, primary contrast within subjects (describes each "
                f"subject's epochs, not a population): tested in {len(ran)} of "
                f"{len(within)} subjects; Holm p < {alpha} with a lower value in "
                f"{lower} and a higher value in {higher}."
            )
    return lines


def _figures(
    epochs: pd.DataFrame,
    samples: pd.DataFrame | None,
    episodes: pd.DataFrame,
    trajectory_episode: int | None,
    table: pd.DataFrame,
    measures: tuple[Measure, ...] = (TIME, SPEED, FORCE),
) -> list[tuple[str, str, Figure]]:
    figs: list[tuple[str, str, Figure]] = [
        (
            "group_cells",
            "Group results per test cell: mean over subjects with its 95% CI "
            "(large markers; open = pre-training, filled = post-training; colour = condition) and "
            "one thin grey line per subject joining that subject's cells within a stage (the "
            "pairing the tests use). Time: geometric means on a log axis.",
            fig_group_cells(epochs, measures),
        ),
        (
            "differences",
            "Within-subject differences in time per epoch as ratios a / b (log "
            "axis; 1 = no difference, < 1 = a faster): per subject the ratio of geometric means "
            "over its epochs with the 95% CI of its within-subject t (grey; describes that "
            "subject's epochs), and the group ratio with the 95% CI of the paired t across "
            "subjects (black).",
            fig_differences(table, TIME),
        ),
        (
            "subject_results",
            "Results for the different subjects (the paper's figure): (a) time "
            "per epoch (geometric mean, log axis), (b) mean speed of the haptic tip, (c) mean "
            "assistive force, per subject. Open markers = pre-training tests, small = policy "
            "training, filled = post-training tests; error bars = 95% CI over the subject's "
            "epochs. Markers only: no line joins different subjects.",
            fig_subject_results(epochs, measures),
        ),
        (
            "learning_curves",
            "Learning curves of the policy-training stage: mean over subjects "
            "with 95% CI bands (time: geometric mean, log axis); red = training epochs, blue = "
            "testing epochs.",
            fig_learning_curves(epochs),
        ),
        (
            "learning_curves_reward_by_subject",
            "Epoch reward per training epoch, per subject (dots: testing epochs).",
            fig_learning_curves_by_subject(epochs, "reward"),
        ),
        (
            "learning_curves_time_by_subject",
            "Time per epoch per training epoch, per subject (dots: testing epochs; log axis).",
            fig_learning_curves_by_subject(epochs, "time_per_epoch_s"),
        ),
    ]
    for measure in measures:
        figs.append(
            (
                f"distribution_{measure.name}",
                f"{measure.label} per subject and test "
                "cell; boxes dashed for pre-training, solid for post-training; points are "
                "epochs" + ("; log axis." if measure.log else "."),
                fig_condition_distributions(epochs, measure),
            )
        )
    if samples is not None and len(samples):
        figs.append(
            (
                "trajectory",
                "One episode's haptic tip path with the assistive force "
                "drawn along it (arrows, coloured by magnitude).",
                fig_trajectory(samples, trajectory_episode, episodes=episodes),
            )
        )
    return figs


def _descriptives(summary: pd.DataFrame, measure: Measure) -> pd.DataFrame:
    sel = summary[summary["measure"] == measure.name]
    if sel.empty:
        return pd.DataFrame()
    sel = sel.copy()
    sel["cell"] = [f"{cell_label((s, c))} ({p})" for s, c, p in zip(sel["stage"], sel["condition"], sel["phase"])]
    sel["text"] = [
        f"{fmt_number(m, measure.decimals)} ± {fmt_number(sd, measure.decimals)} (n={n})"
        if np.isfinite(sd)
        else f"{fmt_number(m, measure.decimals)} (n={n})"
        for m, sd, n in zip(sel["mean"], sel["sd"], sel["n"])
    ]
    order = list(dict.fromkeys(sel["cell"]))
    wide = sel.pivot_table(index="subject", columns="cell", values="text", aggfunc="first")
    return wide.reindex(columns=order).fillna("").reset_index()


def _group_rows(table: pd.DataFrame, measure: Measure) -> pd.DataFrame:
    sel = table[(table["measure"] == measure.name) & (table["level"] == "group")]
    if sel.empty:
        return pd.DataFrame()
    return pd.DataFrame(
        {
            "Contrast / effect": sel["contrast"],
            "Role": sel["role"],
            "Family": [f.split(" | ")[0] for f in sel["family"]],
            "Test": sel["test"],
            "N": sel["n_a"].astype(int),
            "Result": sel["apa"],
            "Holm p": [fmt_p(p, "p") if np.isfinite(p) else "" for p in sel["p_adj"]],
            "Note": [n if not str(n).startswith(NOT_ENOUGH) else "" for n in sel["note"]],
        }
    )


def _within_rows(table: pd.DataFrame, measure: Measure) -> pd.DataFrame:
    sel = table[(table["measure"] == measure.name) & (table["level"] == "subject")]
    if sel.empty:
        return pd.DataFrame()
    student = sel[sel["test"].str.startswith("Student")].set_index(["scope", "contrast"])
    mwu = sel[sel["test"].str.startswith("Mann")].set_index(["scope", "contrast"])
    out = pd.DataFrame(
        {
            "Subject": [k[0] for k in student.index],
            "Contrast": [k[1] for k in student.index],
            "n (a / b)": [f"{int(a)} / {int(b)}" for a, b in zip(student["n_a"], student["n_b"])],
            ("Ratio a / b" if measure.log else "Difference a - b"): [
                fmt_number(e, 3 if measure.log else measure.decimals) for e in student["estimate"]
            ],
            "Student t" + (" (log)" if measure.log else ""): student["apa"].to_numpy(),
            "Holm p": [fmt_p(p, "p") if np.isfinite(p) else "" for p in student["p_adj"]],
            "Mann-Whitney U": mwu["apa"].reindex(student.index).fillna("").to_numpy(),
        }
    )
    return out


# ---------------------------------------------------------------------------------------------
# HTML

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; }
h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 1.8em; }
h3 { margin-top: 1.3em; }
table { border-collapse: collapse; font-size: 0.82em; margin: 0.6em 0 1.2em 0; }
th, td { border: 1px solid #ddd; padding: 3px 6px; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; }
figcaption { font-size: 0.88em; color: #444; }
.meta { color: #666; font-size: 0.9em; } .warn { color: #8a4b00; }
code, .mono { font-family: Menlo, Consolas, monospace; font-size: 0.9em; }
pre.toml { background: #f7f7f7; border: 1px solid #e3e3e3; padding: .6em .8em; font-size: .8em;
           overflow-x: auto; white-space: pre; }
table.policies td { word-break: break-all; max-width: 28em; }
details summary { cursor: pointer; font-weight: bold; }
"""


def _p(text: str, cls: str = "") -> str:
    attr = f' class="{cls}"' if cls else ""
    return f"<p{attr}>{html.escape(text)}</p>"


def _table(df: pd.DataFrame) -> str:
    if df is None or df.empty:
        return _p("(no rows)", "meta")
    return str(df.to_html(index=False, escape=True, na_rep="", border=0))


def _img(png: bytes, caption: str, name: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure id="fig-{html.escape(name)}"><img alt="{html.escape(name)}" '
        f'src="data:image/png;base64,{data}"/><figcaption>{html.escape(caption)}'
        "</figcaption></figure>"
    )


def _versions_table(versions: Mapping[str, str]) -> pd.DataFrame:
    return pd.DataFrame({"Software": list(versions), "Version": [str(v) for v in versions.values()]})


POLICY_COLUMNS = ("policy_id", "subject", "name", "version", "parent_id", "created_at", "sha256")
"""Policy columns shown in the report (the full table, with lineage and hyperparameters, is
written to policies.csv)."""


def _policies_table(policies: pd.DataFrame | None) -> pd.DataFrame:
    """The policies as the report shows them: identity, lineage and checksum only."""
    if policies is None or len(policies) == 0:
        return pd.DataFrame()
    shown = [c for c in POLICY_COLUMNS if c in policies] or list(policies.columns[:4])
    return policies[shown].astype(object).where(policies[shown].notna(), "").astype(str)


def _orders_wide(orders: pd.DataFrame) -> pd.DataFrame:
    """One row per subject, one column per test stage: the conditions in block order."""
    wide = orders.pivot(index="subject", columns="stage", values="order")
    wide = wide.reindex(columns=[s for s in TEST_STAGES if s in wide.columns]).fillna("")
    return wide.rename(columns={s: f"{s} order" for s in wide.columns}).reset_index()


def _rig_of(episodes: pd.DataFrame, policies: pd.DataFrame | None) -> str | None:
    """Where the data come from when the caller does not say: the episodes' ``rig`` column, else
    the rig every policy was trained on (the store's policy ``meta["trained_on"]``, ``"sim"`` for
    the simulator); None when unknown or mixed."""
    found: set[str] = set()
    if "rig" in episodes and len(episodes):
        found = set(episodes["rig"].dropna().astype(str))
    elif policies is not None and len(policies) and "meta" in policies:
        for meta in policies["meta"]:
            if isinstance(meta, str):
                try:
                    meta = json.loads(meta)
                except ValueError:
                    meta = None
            if isinstance(meta, Mapping) and meta.get("trained_on"):
                found.add(str(meta["trained_on"]))
    return found.pop() if len(found) == 1 else None


def _with_force_unit(table: pd.DataFrame, unit: str) -> pd.DataFrame:
    """Rows of measures in newtons relabelled with `unit` (simulator force units in silico)."""
    if unit == "N" or table.empty:
        return table
    out = table.copy()
    rows = out["unit"] == "N"
    out.loc[rows, "unit"] = unit
    for column in ("ci_name", "estimate_name"):
        out.loc[rows, column] = out.loc[rows, column].str.replace("(N)", f"({unit})", regex=False)
    return out


# ---------------------------------------------------------------------------------------------


def build_report(
    episodes: pd.DataFrame,
    samples: pd.DataFrame | None,
    out_dir: str | Path,
    *,
    protocol_text: str | Mapping[str, Any] | None = None,
    questionnaires: pd.DataFrame | None = None,
    policies: pd.DataFrame | None = None,
    software_versions: Mapping[str, str] | None = None,
    rules: StatsRules | None = None,
    title: str = "TAHSC study report",
    dpi: int = 130,
    trajectory_episode: int | None = None,
    withdrawn: int = 0,
    primary: str | None = None,
    rig: str | None = None,
) -> dict[str, Path]:
    """Analyse the study and write the report files into `out_dir`.

    episodes, samples: the tidy tables (samples may be None: the sample-derived measures and the
        trajectory figure are then left out).
    protocol_text: the protocol: its TOML text (shown as a code block; its ``[analysis]
        primary`` names the primary contrast), free text (paragraphs) or a dict of settings.
    primary: the primary contrast, overriding the protocol's ``[analysis] primary``.
    rig: where the data come from, ``"sim"`` for the simulator (forces are then in simulator
        force units) or a rig's name (newtons); default: the episodes' ``rig`` column if any,
        else the rig the policies were trained on (their ``meta["trained_on"]``), else newtons.
    questionnaires: NASA-TLX table; the raw TLX is analysed like the other measures.
    policies: one row per policy with at least ``policy_id`` and ``sha256`` (checksums table).
    software_versions: name -> version; default: Python and the installed packages.
    rules: statistics thresholds and seed (`StatsRules()`).
    dpi: resolution of the PNG figures.
    trajectory_episode: episode for the trajectory figure (default: the first assisted one).
    withdrawn: how many subjects withdrew consent (their data are deleted; stated in the header).

    Returns paths: ``html`` (report.html), ``pdf`` (report.pdf), ``stats`` (stats.csv),
    ``epochs`` (epochs.csv), ``summary`` (subject_summary.csv), ``orders``
    (condition_orders.csv: per subject and test stage the conditions in block order),
    ``policies`` (policies.csv, when a policy table is given), ``figures_dir`` and
    ``figure_<name>`` for each PNG in it.
    """
    rules = rules or StatsRules()
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    versions = dict(software_versions) if software_versions else collect_software_versions()
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")

    has_samples = samples is not None and len(samples) > 0
    metrics = episode_metrics(samples) if has_samples else None
    epochs = epoch_metrics(episodes, metrics)
    declared = primary or primary_from_protocol(protocol_text)
    test_epochs = epochs[epochs["stage"].isin(TEST_STAGES)] if len(epochs) else epochs
    try:
        primary_contrast = resolve_primary(cells_of(test_epochs), declared)
    except ValueError as exc:
        raise ValueError(f"the protocol's [analysis] primary: {exc}") from None
    table = stats_table(
        episodes, samples, questionnaires=questionnaires, rules=rules, epochs=epochs, primary=primary_contrast.name
    )
    unit = force_unit(rig if rig is not None else _rig_of(episodes, policies))
    table = _with_force_unit(table, unit)
    relabel = {m.name: dataclasses.replace(m, unit=unit) for m in MEASURES.values() if m.unit == "N"}
    measured = [relabel.get(m, MEASURES[m]) for m in dict.fromkeys(table["measure"])] if len(table) else []
    figure_measures = tuple(relabel.get(m.name, m) for m in (TIME, SPEED, FORCE))
    summary = subject_summary(epochs, [m.name for m in measured if m.source == "epochs"] or None)
    orders = condition_orders(epochs)
    n_tested = int(test_epochs["subject"].nunique()) if len(test_epochs) else 0

    paths: dict[str, Path] = {"figures_dir": fig_dir}
    paths["stats"] = out / "stats.csv"
    table.to_csv(paths["stats"], index=False)
    paths["orders"] = out / "condition_orders.csv"
    orders.to_csv(paths["orders"], index=False)
    if policies is not None and len(policies):
        paths["policies"] = out / "policies.csv"
        policies.to_csv(paths["policies"], index=False)
    paths["epochs"] = out / "epochs.csv"
    epochs.to_csv(paths["epochs"], index=False)
    paths["summary"] = out / "subject_summary.csv"
    summary.to_csv(paths["summary"], index=False)

    images: list[tuple[str, str, bytes]] = []
    for name, caption, fig in _figures(epochs, samples, episodes, trajectory_episode, table, figure_measures):
        png = figure_png(fig, dpi=dpi)
        path = fig_dir / f"{name}.png"
        path.write_bytes(png)
        paths[f"figure_{name}"] = path
        images.append((name, caption, png))

    study = (
        ", ".join(sorted(set(map(str, episodes.get("study", pd.Series(dtype=str)).dropna())))) if len(episodes) else ""
    )
    contrasts = design_contrasts(cells_of(epochs[epochs["stage"].isin(TEST_STAGES)]) if len(epochs) else set())
    design_cells = list(dict.fromkeys(c for k in contrasts for c in (k.a, k.b)))
    warnings = data_warnings(epochs, design_cells)
    head = headline(
        table,
        [m for m in measured if m.name in {x.name for x in (*PRIMARY_MEASURES, RAW_TLX)}],
        rules,
        primary_contrast,
    )
    head.append(sensitivity_statement(n_tested, rules))
    toml_text = protocol_toml(protocol_text)
    protocol = describe_protocol(protocol_text) if toml_text is None else []
    design = describe_design(epochs, episodes)
    statistics = describe_statistics(
        rules, primary_contrast, n_subjects=n_tested, declared=declared is not None, force=unit
    )
    policy_table = _policies_table(policies)
    n_subjects = int(epochs["subject"].nunique()) if len(epochs) else 0
    gone = f" ({withdrawn} more withdrew consent; their data are deleted)" if withdrawn > 0 else ""
    meta = (
        f"Study: {study or 'n/a'} · {n_subjects} subjects{gone} · {len(episodes)} episodes · "
        f"{len(epochs)} epochs · generated {generated}"
    )

    # --- HTML ---------------------------------------------------------------------------------
    parts = [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        _p(meta, "meta"),
        "<h2>Summary</h2>",
        "<ul>" + "".join(f"<li>{html.escape(t)}</li>" for t in head) + "</ul>",
    ]
    if warnings:
        parts.append(
            "<h3>Data remarks</h3><ul>" + "".join(f"<li class='warn'>{html.escape(w)}</li>" for w in warnings) + "</ul>"
        )
    parts.append("<h2>Methods</h2><h3>Protocol</h3>" + "".join(_p(t) for t in protocol))
    if toml_text is not None:
        parts.append(f"<pre class='toml'><code>{html.escape(toml_text)}</code></pre>")
    parts.append("<h3>Data</h3>" + "".join(_p(t) for t in design))
    if not orders.empty:
        parts.append(
            "<p><b>Condition order per subject</b> (blocks of each test stage, in the "
            "order given; also condition_orders.csv)</p>" + _table(_orders_wide(orders))
        )
    parts.append("<h3>Statistical analysis</h3>" + "".join(_p(t) for t in statistics))
    parts.append("<h2>Results</h2>")
    by_name = {name: (caption, png) for name, caption, png in images}
    for name in ("group_cells", "differences", "subject_results"):
        parts.append(_img(by_name[name][1], by_name[name][0], name))
    for measure in measured:
        parts.append(f"<h3>{html.escape(measure.label_with_unit)}</h3>")
        parts.append("<p><b>Across subjects</b></p>" + _table(_group_rows(table, measure)))
        if measure.within and measure.source == "epochs":
            parts.append(
                f"<details><summary>Within each subject ({html.escape(measure.label)})"
                f"</summary>{_table(_within_rows(table, measure))}</details>"
            )
            parts.append(
                f"<details><summary>Descriptives per subject "
                f"({html.escape(measure.label_with_unit)}: mean ± SD (n epochs))"
                f"</summary>{_table(_descriptives(summary, measure))}</details>"
            )
        dist = by_name.get(f"distribution_{measure.name}")
        if dist:
            parts.append(_img(dist[1], dist[0], f"distribution_{measure.name}"))
    parts.append("<h2>Learning curves</h2>")
    for name in ("learning_curves", "learning_curves_reward_by_subject", "learning_curves_time_by_subject"):
        parts.append(_img(by_name[name][1], by_name[name][0], name))
    if "trajectory" in by_name:
        parts.append("<h2>Trajectory</h2>" + _img(by_name["trajectory"][1], by_name["trajectory"][0], "trajectory"))
    parts.append("<h2>Policies</h2>")
    parts.append(
        policy_table.to_html(index=False, escape=True, border=0, classes="policies")
        if not policy_table.empty
        else _p("No policy table was given.", "meta")
    )
    parts.append("<h2>Software</h2>" + _table(_versions_table(versions)))
    parts.append(
        "<h2>All tests</h2><details><summary>Stats table "
        f"({len(table)} rows; also stats.csv)</summary>"
        + _table(table.drop(columns=["family"]).round(6))
        + "</details>"
    )
    parts.append("</body></html>")
    paths["html"] = out / "report.html"
    paths["html"].write_text("\n".join(parts), encoding="utf-8")

    # --- PDF ----------------------------------------------------------------------------------
    blocks: list[tuple[str, str]] = [("title", title), ("p", meta), ("h1", "Summary")]
    blocks += [("p", "- " + t) for t in head]
    if warnings:
        blocks += [("h2", "Data remarks")] + [("p", "- " + w) for w in warnings]
    blocks += [("h1", "Methods"), ("h2", "Protocol")] + [("p", t) for t in protocol]
    if toml_text is not None:
        blocks.append(("mono", toml_text))
    blocks += [("h2", "Data")] + [("p", t) for t in design]
    if not orders.empty:
        wide = _orders_wide(orders)
        blocks.append(("p", "Condition order per subject (blocks of each test stage):"))
        blocks.append(
            (
                "mono",
                "\n".join(
                    "  ".join(f"{str(v):<24}" for v in row).rstrip()
                    for row in [list(wide.columns), *wide.to_numpy().tolist()]
                ),
            )
        )
    blocks += [("h2", "Statistical analysis")] + [("p", t) for t in statistics]
    blocks.append(("h1", "Results across subjects"))
    for measure in measured:
        rows = _group_rows(table, measure)
        if rows.empty:
            continue
        blocks.append(("h2", measure.label_with_unit))
        lines = []
        for _, r in rows.iterrows():
            result = r["Result"] + (f"; Holm {r['Holm p']}" if r["Holm p"] else "")
            lines.append(f"{r['Contrast / effect']}  |  {r['Test']}  |  N = {r['N']}")
            # wrapped: a mono line longer than the page is cut off
            lines += textwrap.wrap(result, width=108, initial_indent="    ", subsequent_indent="      ")
        blocks.append(("mono", "\n".join(lines)))
    blocks.append(("h1", "Policies"))
    if policy_table.empty:
        blocks.append(("p", "No policy table was given."))
    else:
        cols = [c for c in ("policy_id", "subject", "sha256") if c in policy_table] or list(policy_table.columns[:3])
        # two lines per policy so the 64-character checksum fits the page width
        lines = []
        for row in policy_table[cols].to_numpy():
            values = dict(zip(cols, map(str, row)))
            lines.append("  ".join(f"{k}: {v}" for k, v in values.items() if k != "sha256"))
            if "sha256" in values:
                lines.append(f"    sha256: {values['sha256']}")
        blocks.append(("mono", "\n".join(lines)))
    blocks.append(("h1", "Software"))
    blocks.append(("mono", "\n".join(f"{k:<14} {v}" for k, v in versions.items())))
    blocks.append(("p", "The per-subject tests and the full stats table are in report.html and stats.csv."))
    paths["pdf"] = write_pdf(out / "report.pdf", blocks, [(caption, png) for _, caption, png in images], title=title)
    return paths
