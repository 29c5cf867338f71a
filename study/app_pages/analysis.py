"""Analysis: the report's figures and tables for the study or one subject (analysis.report, built
in the runner), and the downloads: report HTML/PDF, the tidy tables as CSV, a BIDS dataset."""

from functools import partial

import pandas as pd
import streamlit as st

from tahsc.analysis.figures import fig_trajectory
from tahsc.study.app_data import build_export_zip, build_study_report, existing_report, file_age
from tahsc.study.app_state import frame, job_status
from tahsc.subjects.tables import episodes_table, samples_table

f = frame()
ctx, runner, store, study = f.ctx, f.runner, f.store, f.study
st.title("Analysis")

episodes = episodes_table(store, study)
subjects = sorted(episodes["subject"].unique()) if len(episodes) else []
scope = st.radio(
    "Scope",
    ["study", *subjects],
    horizontal=True,
    key="analysis-scope",
    format_func=lambda s: f"Whole study ({len(subjects)} subjects)" if s == "study" else f"Subject {s}",
)
subject = None if scope == "study" else scope
shown = episodes if subject is None else episodes[episodes["subject"] == subject]
st.caption(
    f"{len(shown)} episodes ({int((shown['outcome'] == 'failed').sum())} failed, kept and flagged) in study `{study}`."
)
if episodes.empty:
    st.info("No episodes yet: run a block on the Session page first.")
    st.stop()

# ---- the report (built in the runner: it takes a few seconds) ----------------------------------
job_name = f"report-{study}-{subject or 'all'}"
job = runner.job(job_name)
building = job is not None and job.running
c = st.columns([1, 3])
if c[0].button("Build the report", key="build-report", type="primary", disabled=building):
    runner.submit(job_name, partial(build_study_report, runner.store, study, subject))
    st.rerun()

with c[1]:
    job_status(runner, job_name, "Building the report")

paths = existing_report(ctx.data_dir, study, subject)
if paths is None:
    st.caption("No report for this scope yet.")
else:
    st.caption(f"Report built {file_age(paths.html)} (rebuild it after new episodes).")
    d = st.columns(4)
    d[0].download_button(
        "Report (HTML)",
        paths.html.read_bytes(),
        file_name=(f"report-{study}-{subject or 'all'}.html"),
        mime="text/html",
        key="dl-html",
    )
    if paths.pdf is not None:
        d[1].download_button(
            "Report (PDF)",
            paths.pdf.read_bytes(),
            file_name=(f"report-{study}-{subject or 'all'}.pdf"),
            mime="application/pdf",
            key="dl-pdf",
        )
    if paths.stats is not None:
        d[2].download_button(
            "Statistics (CSV)",
            paths.stats.read_bytes(),
            file_name=f"stats-{study}-{subject or 'all'}.csv",
            mime="text/csv",
            key="dl-stats",
        )
    tabs = st.tabs(["Figures", "Statistics", "Subjects", "Epochs"])
    with tabs[0]:
        figures = list(paths.figures)
        order = ["subject_results", "learning_curves"]
        figures.sort(key=lambda kv: (order.index(kv[0]) if kv[0] in order else 9, kv[0]))
        if figures:  # the paper's figure wide, the others two by two
            st.image(str(figures[0][1]), caption=figures[0][0].replace("_", " "))
            grid = st.columns(2)
            for k, (name, png) in enumerate(figures[1:]):
                grid[k % 2].image(str(png), caption=name.replace("_", " "))
    with tabs[1]:
        if paths.stats is not None:
            stats = pd.read_csv(paths.stats)
            group = stats[stats["level"] == "group"] if "level" in stats else stats
            st.markdown("**Across subjects**")
            st.dataframe(group, hide_index=True)
            with st.expander(f"All tests ({len(stats)} rows)"):
                st.dataframe(stats, hide_index=True)
    with tabs[2]:
        if paths.summary is not None:
            st.dataframe(pd.read_csv(paths.summary), hide_index=True)
    with tabs[3]:
        if paths.epochs is not None:
            st.dataframe(pd.read_csv(paths.epochs), hide_index=True)

# ---- one episode -------------------------------------------------------------------------------
with st.expander("One episode's trajectory"):
    ok = shown[shown["outcome"] != "failed"]
    if len(ok):
        eid = st.selectbox(
            "Episode",
            ok["episode_id"].tolist()[::-1],
            key="traj-episode",
            format_func=lambda i: (lambda r: f"{i}: {r.subject} {r.stage} {r.condition} epoch {r.epoch} {r.phase}")(
                ok[ok.episode_id == i].iloc[0]
            ),
        )
        st.pyplot(fig_trajectory(samples_table(store, [eid]), eid, episodes=shown), width="content")

# ---- exports ------------------------------------------------------------------------------------
with st.container(border=True):
    st.subheader("Exports of the whole study")
    st.caption(
        "The study's tables, zipped: episodes.csv, samples.csv, questionnaires.csv and "
        "questionnaires_declined.csv with JSON sidecars of their columns; or a BIDS "
        "motion dataset."
    )
    e = st.columns(2)
    for col, fmt in zip(e, ("csv", "bids")):
        name = f"export-{study}-{fmt}"
        job = runner.job(name)
        target = ctx.data_dir / "exports" / f"{study}-{fmt}.zip"
        with col:
            if st.button(
                f"Prepare the {fmt.upper()} export", key=f"prep-{fmt}", disabled=job is not None and job.running
            ):
                runner.submit(name, partial(build_export_zip, runner.store, study, fmt))
                st.rerun()
            job_status(runner, name, f"Preparing the {fmt.upper()} export")
            if target.is_file() and (job is None or not job.running):
                st.download_button(
                    f"Download {target.name}",
                    target.read_bytes(),
                    file_name=target.name,
                    mime="application/zip",
                    key=f"dl-{fmt}",
                )
                st.caption(f"Prepared {file_age(target)}.")
