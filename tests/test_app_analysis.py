"""The Analysis page: the report is built in the runner (for the study or one subject), its
figures and tables are shown, and the downloads are the report (HTML, PDF), the CSV export and a
BIDS dataset."""

from __future__ import annotations

import io
import zipfile

from app_kit import app, button, copy_of, downloads, new_data_dir, no_exception, s00_done, study_done, texts, wait_until

__all__ = ["downloads", "s00_done", "study_done"]


def test_report_and_downloads(study_done, tmp_path, monkeypatch, downloads):
    data = copy_of(study_done, tmp_path)
    at = app(data, monkeypatch, "app_pages/analysis.py")
    no_exception(at)
    assert any("No report for this scope yet" in c for c in texts(at.caption))

    button(at, "Build the report").click().run()
    wait_until(at, lambda a: "Report (HTML)" in [b.label for b in a.download_button], timeout=90, what="the report")
    assert not at.error
    html = downloads["report-apptiny-all.html"].decode()
    assert "<h1>TAHSC study &#x27;apptiny&#x27;</h1>" in html and "Learning curves" in html
    assert downloads["report-apptiny-all.pdf"].startswith(b"%PDF")
    assert b"measure" in downloads["stats-apptiny-all.csv"].splitlines()[0]
    figures = list(at.image)
    assert len(figures) >= 5  # subject results, learning curves, distributions, trajectory
    assert (data / "reports" / "apptiny" / "all-subjects" / "report.html").is_file()

    # one subject's report
    at.radio(key="analysis-scope").set_value("S01").run()
    assert any("No report for this scope yet" in c for c in texts(at.caption))
    button(at, "Build the report").click().run()
    wait_until(at, lambda a: "report-apptiny-S01.html" in downloads, timeout=90, what="S01's report")
    assert "subject S01" in downloads["report-apptiny-S01.html"].decode()

    # exports, as `tahsc export` writes them
    button(at, "Prepare the CSV export").click().run()
    wait_until(at, lambda a: "apptiny-csv.zip" in downloads, what="the CSV export")
    with zipfile.ZipFile(io.BytesIO(downloads["apptiny-csv.zip"])) as zf:
        names = set(zf.namelist())
        assert {"apptiny-csv/episodes.csv", "apptiny-csv/samples.csv", "apptiny-csv/questionnaires.csv"} <= names
        episodes = zf.read("apptiny-csv/episodes.csv").decode().splitlines()
    assert len(episodes) == 1 + 6 + 14
    button(at, "Prepare the BIDS export").click().run()
    wait_until(at, lambda a: "apptiny-bids.zip" in downloads, what="the BIDS export")
    with zipfile.ZipFile(io.BytesIO(downloads["apptiny-bids.zip"])) as zf:
        names = zf.namelist()
    assert "apptiny-bids/dataset_description.json" in names
    assert any(n.endswith("_motion.tsv") for n in names)
    no_exception(at)


def test_no_episodes_yet(tmp_path, monkeypatch):
    at = app(new_data_dir(tmp_path), monkeypatch, "app_pages/analysis.py")
    no_exception(at)
    assert any("No episodes yet" in i for i in texts(at.info))
