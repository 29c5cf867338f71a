"""The report builds: self-contained HTML (APA results, embedded figures), PDF, PNGs, CSV."""

from __future__ import annotations

import html
import re

import pandas as pd
import pytest

from bench.report import bench_report
from tahsc.analysis.report import build_report

try:
    from test_analysis_synth import make_questionnaires, make_study
except ImportError:  # pragma: no cover
    from tests.test_analysis_synth import make_questionnaires, make_study

SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    episodes, samples = make_study(6, epochs_per_cell=4, training_epochs=10, n_samples=30)
    policies = pd.DataFrame(
        {"policy_id": ["P-zero", "P-own-S01"], "subject": ["S00", "S01"], "sha256": [SHA, "0" * 64]}
    )
    out = tmp_path_factory.mktemp("report")
    paths = build_report(
        episodes,
        samples,
        out,
        questionnaires=make_questionnaires(6),
        policies=policies,
        protocol_text={"pre": {"epochs_per_condition": 4}, "training_epochs": 10, "counterbalanced": True},
        software_versions={"python": "3.11", "numpy": "9.9.9"},
    )
    return paths, paths["html"].read_text(encoding="utf-8")


def test_files_exist(report):
    paths, _ = report
    for key in ("html", "pdf", "stats", "epochs", "summary", "figures_dir"):
        assert paths[key].exists(), key
    pngs = sorted(p.name for p in paths["figures_dir"].glob("*.png"))
    assert {"subject_results.png", "learning_curves.png", "trajectory.png", "distribution_time_per_epoch_s.png"} <= set(
        pngs
    )
    assert all(paths["figures_dir"].joinpath(p).read_bytes().startswith(b"\x89PNG") for p in pngs)
    pdf = paths["pdf"].read_bytes()
    assert pdf.startswith(b"%PDF") and pdf.rstrip().endswith(b"%%EOF") and len(pdf) > 50_000


def test_html_is_self_contained_with_figures(report):
    paths, text = report
    n_png = len(list(paths["figures_dir"].glob("*.png")))
    assert text.count('src="data:image/png;base64,') == n_png
    assert not re.search(r'(src|href)="(https?:)?//', text)


def test_html_has_the_apa_results(report):
    paths, text = report
    stats = pd.read_csv(paths["stats"], keep_default_na=False, na_values=[""])
    primary = stats.iloc[0]  # the primary test comes first
    assert (primary["contrast"], primary["test"]) == ("post:own vs post:none", "paired t (log)")
    assert primary["family"].startswith("primary | ")
    assert re.fullmatch(
        r"t\(5\) = -\d+\.\d\d, p [<=] \.\d{3}, d_z = -\d+\.\d\d, "
        r"95% CI \[-\d+\.\d\d, -\d+\.\d\d\], ratio = 0\.\d{3}, "
        r"95% CI \[0\.\d{3}, 0\.\d{3}\]",
        primary["apa"],
    )
    summary = text[text.index("<h2>Summary</h2>") : text.index("<h2>Methods</h2>")]
    assert summary.index("Primary test (post:own vs post:none") < summary.index("paper contrast")
    assert html.escape(primary["apa"]) in summary
    within = stats[(stats["scope"] == "S03") & stats["test"].str.startswith("Student")].iloc[0]
    assert html.escape(within["apa"]) in text and within["apa"].startswith("t(")
    assert "Raw NASA-TLX" in text and "RM-ANOVA" in text and "MixedLM" in text
    assert "Sensitivity: with N = 6 subjects" in summary and "2.48" not in summary
    assert "|d_z| &gt;= 1.43 with 80% power" in summary


def test_html_methods_policies_and_versions(report):
    paths, text = report
    block = text[text.index("<pre class='toml'><code>") :]
    block = block[: block.index("</code></pre>")]
    assert "training_epochs = 10" in block and "[pre]\nepochs_per_condition = 4" in block
    assert "N &gt;= 6" in text and "Holm" in text and "log scale in every test" in text
    assert "a family of its own" in text and "noncentral" in text
    assert SHA in text and "policies.csv" not in paths["html"].name
    assert pd.read_csv(paths["policies"])["sha256"].tolist() == [SHA, "0" * 64]
    assert "9.9.9" in text
    orders = pd.read_csv(paths["orders"])
    assert set(orders["stage"]) == {"pre", "post"}
    assert orders[orders["stage"] == "post"]["order"].unique().tolist() == ["own, none"]
    assert "Condition order per subject" in text


def test_protocol_as_text(tmp_path):
    episodes, samples = make_study(2, epochs_per_cell=3, training_epochs=5, n_samples=20)
    paths = build_report(
        episodes, samples, tmp_path, dpi=50, protocol_text="First paragraph of the protocol.\n\nSecond paragraph."
    )
    text = paths["html"].read_text()
    assert "<p>First paragraph of the protocol.</p>" in text and "<p>Second paragraph.</p>" in text
    assert "No policy table was given." in text


PROTOCOL = """format = "tahsc-protocol/1"
name = "t"

[policy_zero]
subject = "S00"

[analysis]
primary = "post:own vs pre:policy-zero"
"""


def test_toml_protocol_names_the_primary_and_units_follow_the_rig(tmp_path):
    episodes, samples = make_study(3, epochs_per_cell=3, training_epochs=5, n_samples=20)
    subject0 = episodes[episodes["subject"] == "S00"]
    subject0 = subject0[subject0["stage"] == "training"]  # Subject 0: no test blocks
    data = pd.concat([subject0, episodes[episodes["subject"] != "S00"]])
    paths = build_report(data, samples, tmp_path, dpi=40, protocol_text=PROTOCOL, rig="sim")
    stats = pd.read_csv(paths["stats"], keep_default_na=False, na_values=[""])
    assert stats.iloc[0]["contrast"] == "post:own vs pre:policy-zero"
    assert stats.iloc[0]["role"] == "primary"
    text = paths["html"].read_text()
    assert "named by the protocol&#x27;s [analysis] primary" in text
    assert "Mean force (simulator force units)" in text
    assert set(stats.loc[stats["measure"] == "mean_force_n", "unit"]) == {"simulator force units"}
    assert "No epochs in" not in text  # Subject 0 lacking test blocks is the design
    assert "S00 took no pre- or post-training tests" in text
    policies = pd.DataFrame({"policy_id": ["P1"], "sha256": [SHA], "meta": ['{"trained_on": "sim", "seed": 3}']})
    again = build_report(data, None, tmp_path / "pol", dpi=40, policies=policies)
    assert "Mean force (simulator force units)" in again["html"].read_text()
    with pytest.raises(
        ValueError,
        match=r"\[analysis\] primary: the primary contrast "
        r"'own vs zero' is not a planned contrast",
    ):
        build_report(
            data,
            samples,
            tmp_path / "bad",
            dpi=40,
            protocol_text=PROTOCOL.replace("post:own vs pre:policy-zero", "own vs zero"),
        )


def test_bench_runs_small():
    result = bench_report(2, samples_per_episode=20)
    assert result["n_subjects"] == 2 and result["build_report_s"] > 0
    assert result["n_stats_rows"] > 50
