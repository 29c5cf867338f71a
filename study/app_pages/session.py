"""Session: pick a subject and a rig, see where the subject is in the protocol, start or continue
the next block, watch the episode live, give each episode its outcome, pause or abort; the
NASA-TLX after each test block. The work runs in the runner (study/runner.py); this page reads
its state, polling with st.fragment."""

import altair as alt
import numpy as np
import pandas as pd
import streamlit as st

from tahsc.study.app_data import TLX_SCALES, describe_slot, plan_table, questionnaires, role_label
from tahsc.study.app_state import describe_error, flash, frame, pin_field, pin_ok, show_error, tab_id
from tahsc.study.run_view import RunPhase, RunView
from tahsc.study.runner import STORE_RIGS, RunnerError, SubjectRun, rig_options
from tahsc.study.services import Position, subject_position, tlx_due
from tahsc.subjects import SAMPLE_VALUE_COLUMNS
from tahsc.subjects.tables import episodes_table

f = frame()
ctx, runner, store, study = f.ctx, f.runner, f.store, f.study
tab = tab_id()
st.title("Session")

subjects = [s["code"] for s in store.list_subjects(study)]
if not subjects:
    st.info("No subject registered in this study yet.")
    st.page_link("app_pages/subjects.py", label="Register a subject", icon=":material/group:")
    st.stop()
rigs = {o.name: o for o in rig_options()}
left, right = st.columns([1, 3])
subject = left.selectbox(
    "Subject",
    subjects,
    key="session-subject",
    help="Each subject's session is kept in the store: choose a subject to "
    "see where they are; nothing starts until you press Start.",
)
rig = right.radio(
    "Rig",
    list(rigs),
    key="session-rig",
    horizontal=True,
    format_func=lambda name: rigs[name].label + ("" if rigs[name].available else " (unavailable)"),
)
option = rigs[rig]
if not option.available:
    st.warning(f"The {option.label.lower()} is {option.note}. Check the devices in Settings.")
elif rig != "simulated":
    st.caption(
        f"{option.label}: {option.note}. The first block records the subject's "
        "demonstrations (unassisted episodes) and calibrates x; the sidebar's e-stop cuts "
        "the force and force-stops the arm at once. It does not replace the hardware stop."
    )
simulated = rig == "simulated"
rig_verdict = rig in ("simulated", "emulated")  # a simulated user: the rig's verdict may label
MSG = f"session-msg-{subject}"


# ---- actions (callbacks: they only call the runner and note what went wrong) --------------------
def _note(e: Exception) -> None:
    """Keep a refusal to show in the panel: shown at least once, then gone at the session's
    next change (a stale error never stays on screen)."""
    st.session_state[MSG] = {"text": describe_error(e), "shown": False}


def _run() -> SubjectRun:
    """The subject's run in this process (the buttons that need one are shown with it)."""
    run = runner.get_run(study, subject)
    if run is None:
        raise RunnerError(f"{subject}'s session is not open in this app: start or continue the block first")
    return run


def _start() -> None:
    try:
        run = runner.ensure_run(study, subject, rig)
        run.set_options(
            auto_label=st.session_state.get(f"auto-{subject}", False),
            pace=st.session_state.get(f"pace-{subject}", True),
        )
        run.start_block(tab, estopped=ctx.estop_at() is not None)
        st.session_state.pop(MSG, None)
    except Exception as e:
        _note(e)


def _label(outcome: str, token: str) -> None:
    try:
        _run().label(tab, outcome, token)
        st.session_state.pop(MSG, None)
    except Exception as e:
        _note(e)


def _pause() -> None:
    try:
        _run().pause(tab)
        st.session_state.pop(MSG, None)
    except Exception as e:
        _note(e)


def _take_over() -> None:
    run = runner.get_run(study, subject)
    if run is not None:  # the button is shown with the run another tab drives
        run.claim(tab, force=True)
    st.session_state.pop(MSG, None)


def _option(name: str) -> None:
    run = runner.get_run(study, subject)
    if run is not None:
        run.set_options(**{name: st.session_state[f"{name.split('_')[0]}-{subject}"]})


# ---- the live panel -----------------------------------------------------------------------------
def _frame_of(samples: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame(samples, columns=list(SAMPLE_VALUE_COLUMNS))
    df["speed_mm_s"] = np.linalg.norm(df[["haptic_vx_mm_s", "haptic_vy_mm_s", "haptic_vz_mm_s"]].to_numpy(), axis=1)
    df["force_n"] = np.linalg.norm(df[["force_x_n", "force_y_n", "force_z_n"]].to_numpy(), axis=1)
    step = max(1, len(df) // 400)
    return df.iloc[::step]


def _episode_view(samples: np.ndarray | None, title: str) -> None:
    if samples is None or len(samples) == 0:
        st.caption("Waiting for the first samples…")
        return
    df = _frame_of(samples)
    a, b = st.columns([3, 2])
    with a:
        path = (
            alt.Chart(df)
            .mark_line(color="#333")
            .encode(
                x=alt.X("haptic_x_mm:Q", title="haptic tip x (mm)"),
                y=alt.Y("haptic_z_mm:Q", title="haptic tip z (mm)"),
                order="time_s:Q",
            )
        )
        tip = (
            alt.Chart(df.tail(1))
            .mark_point(size=120, filled=True, color="#c62828")
            .encode(x="haptic_x_mm:Q", y="haptic_z_mm:Q")
        )
        st.altair_chart((path + tip).properties(title=title, height=260), width="stretch")
    with b:
        st.line_chart(df, x="time_s", y="force_n", x_label="time (s)", y_label="|f_H| (N)", color="#c62828", height=150)
        st.line_chart(
            df, x="time_s", y="speed_mm_s", x_label="time (s)", y_label="speed (mm/s)", color="#1565c0", height=150
        )


def _where(pos: Position) -> None:
    nxt = pos.next
    if nxt is None:
        return
    cols = st.columns(4)
    stages = [s["stage"] for s in pos.plan]
    blocks = pos.plan[nxt.stage_index]["blocks"]
    cols[0].metric("Stage", nxt.stage, f"{nxt.stage_index + 1} of {len(stages)}", delta_color="off", delta_arrow="off")
    cols[1].metric("Block", f"{nxt.block + 1} of {len(blocks)}", nxt.condition, delta_color="off", delta_arrow="off")
    cols[2].metric(
        "Epoch", f"{nxt.epoch} of {blocks[nxt.block]['epochs']}", nxt.phase, delta_color="off", delta_arrow="off"
    )
    cols[3].metric(
        "Episode",
        f"{nxt.episode + 1} of 2",
        "to the goal" if nxt.episode == 0 else "back",
        delta_color="off",
        delta_arrow="off",
    )


def panel() -> None:
    run = runner.get_run(study, subject)
    viewer = run is not None and not run.claim(tab)  # claim: this tab drives if nobody else
    view = run.view() if run is not None else None
    pos = subject_position(store, study, subject)
    phase = view.phase if view else RunPhase.IDLE

    signature = (phase, pos.done, pos.status, len(view.history) if view else 0, viewer)
    key = f"session-sig-{subject}"
    changed = st.session_state.get(key) not in (None, signature)
    st.session_state[key] = signature
    note = st.session_state.get(MSG)
    if changed and note and note["shown"]:
        st.session_state.pop(MSG, None)  # a refusal of before is stale once the session moved on
    if changed:
        st.rerun(scope="app")  # the rest of the page (TLX, episodes table) follows

    if viewer and view is not None:
        st.warning(
            f"Another tab drives {subject}'s session (it polled {view.driver_age_s:.0f} s ago). This tab only watches."
        )
        st.button("Take over here", key="take-over", on_click=_take_over)
    note = st.session_state.get(MSG)
    if note:
        st.error(note["text"])
        note["shown"] = True

    status = pos.status if phase in ("idle", "paused", "error", "finished", "aborted") else phase.replace("_", " ")
    head = st.columns([2, 3])
    head[0].markdown(
        f"**{subject}** · {role_label(pos)}"
        f" · status **{status}**"
        + (f" · session {pos.session} on `{pos.rig}`" if pos.session else "")
        + (f" · x = {pos.x_mm_s:.0f} mm/s" if pos.x_mm_s else "")
    )
    head[1].progress(pos.done / max(pos.total, 1), text=f"{pos.done} of {pos.total} episodes of the plan")
    _where(pos)
    st.caption("Next: " + describe_slot(pos.next, pos.plan))

    if view and view.error:
        st.error(view.error)
    if view and view.message and phase in ("paused", "error", "finished", "aborted"):
        (st.warning if "stop" in view.message.lower() else st.info)(view.message)

    disabled = viewer
    if rig_verdict and pos.status != "finished":  # reachable during a block too
        _label_options(view, disabled)
    if view is not None and phase in ("running", "stopping", "opening"):
        live = view.live
        t = 0.0 if live is None or len(live) == 0 else float(live[-1][0])
        m = st.columns(4)
        m[0].metric("Episode timer", f"{t:.1f} s")
        if live is not None and len(live):
            m[1].metric("Assistive force", f"{np.linalg.norm(live[-1][7:10]):.2f} N")
            m[2].metric("Tip speed", f"{np.linalg.norm(live[-1][4:7]):.0f} mm/s")
            m[3].metric("Steps", f"{len(live)}")
        if phase == "opening" or (not simulated and pos.x_mm_s is None):
            st.info(
                "Opening the session: recording the demonstrations (unassisted), then calibrating x…"
                if not simulated
                else "Opening the session (demonstrations, calibration of x)…"
            )
        elif phase == "stopping":
            st.warning("Stopping…")
        _episode_view(live, "Episode in progress")
        st.button(
            "Pause (stops this episode; it is repeated later)",
            key="pause",
            on_click=_pause,
            disabled=disabled or phase != "running",
        )
    elif view is not None and view.awaiting is not None and phase == "awaiting_label":
        aw = view.awaiting
        verdict = (
            "reached the goal"
            if aw.rig_outcome == "successful"
            else "hit the time limit"
            if aw.timeout
            else aw.rig_outcome
        )
        st.subheader("How did the episode go?")
        st.caption(
            f"{aw.duration_s:.2f} s, mean speed {aw.mean_speed_mm_s:.0f} mm/s, "
            f"mean force {aw.mean_force_n:.2f} N; the {'simulator' if simulated else 'rig'}"
            f" says: {verdict}. Training waits for your verdict."
        )
        b = st.columns(3)
        b[0].button(
            "Successful",
            key="label-successful",
            type="primary",
            shortcut="1",
            on_click=_label,
            args=("successful", aw.token),
            disabled=disabled,
            width="stretch",
            help="The ball reached the goal (+10, absorbing).",
        )
        b[1].button(
            "Unsuccessful",
            key="label-unsuccessful",
            shortcut="2",
            on_click=_label,
            args=("unsuccessful", aw.token),
            disabled=disabled,
            width="stretch",
            help="The episode ended without reaching the goal (-10, absorbing).",
        )
        b[2].button(
            "Failed: repeat",
            key="label-failed",
            shortcut="3",
            on_click=_label,
            args=("failed", aw.token),
            disabled=disabled,
            width="stretch",
            help="Ball dropped, device problem, subject distracted: kept, flagged, not "
            "learned from, and the episode is repeated.",
        )
        _episode_view(view.last_samples, "The episode just run")
    elif pos.status == "finished" or phase == "finished":
        st.success(f"{subject} has finished the protocol.")
    else:
        nxt = pos.next
        starting = (
            nxt is not None
            and nxt.epoch == 1
            and nxt.episode == 0
            and (nxt.phase == ("train" if nxt.train_block else "test"))
        )
        label = ("Start" if starting else "Continue") + " the block"
        if nxt is not None:
            label += f": {nxt.stage} · {nxt.condition}"
        pending = tlx_due(store, study, subject)
        st.button(
            label,
            key="start-block",
            type="primary",
            on_click=_start,
            disabled=(disabled or not option.available or ctx.estop_at() is not None or bool(pending)),
        )
        if ctx.estop_at() is not None:
            st.caption("The e-stop is latched: release it in the sidebar first.")
        if pending:
            st.caption(
                "The NASA-TLX of the last test block comes first: fill it in below (or "
                "mark it declined), then the next block can start."
            )
        backup = view.backup if view else None
        if backup is not None:
            if backup.error:
                st.warning(f"The automatic backup after the block failed: {backup.error}")
            else:
                st.caption(f"The study store was backed up at {backup.at.astimezone():%H:%M:%S} after the block.")


def _label_options(view: RunView | None, disabled: bool) -> None:
    """Auto-label (and, on the simulator, the pace): shown before, during and after a block,
    so switching it never needs a pause; the runner reads it before each verdict. `view`: the
    subject's run in this process, if any."""
    if view is not None:  # the run's settings are the truth (another tab may set them)
        st.session_state[f"auto-{subject}"] = view.auto_label
        st.session_state[f"pace-{subject}"] = view.pace
    st.session_state.setdefault(f"auto-{subject}", False)
    st.session_state.setdefault(f"pace-{subject}", True)
    o = st.columns(2)
    o[0].toggle(
        "Auto-label (simulator)" if simulated else "Auto-label (the rig's verdict)",
        key=f"auto-{subject}",
        on_change=_option,
        args=("auto_label",),
        disabled=disabled,
        help="The rig's verdict (reached the goal / time limit) labels each episode, "
        "from the next verdict on (also in the middle of a block); off: you press "
        "the outcome button after each episode, as at the real rig.",
    )
    if simulated:
        o[1].toggle(
            "Real-time pace",
            key=f"pace-{subject}",
            on_change=_option,
            args=("pace",),
            disabled=disabled,
            help="Run the simulator at the speed of a person (else as fast as it can).",
        )


def safe_panel() -> None:
    try:
        panel()
    except Exception as e:  # a fragment rerun is outside the app's own guard
        show_error(e, "The session panel failed")


active = runner.get_run(study, subject)
fast = active is not None and (active.active or active.phase == "awaiting_label")
st.fragment(safe_panel, run_every=1.0 if fast else 2.0)()

# ---- NASA-TLX after each test block --------------------------------------------------------------
NOT_RATED = "not rated"
TLX_STEPS = [NOT_RATED, *range(0, 101, 5)]
due = tlx_due(store, study, subject)
for stage, condition in due:
    form = f"tlx-{stage}-{condition}"
    with st.form(form, border=True):
        st.subheader(f"NASA-TLX: {stage} · {condition}")
        st.caption(
            "Raw TLX: the subject rates the block just done on each scale (0-100). "
            "Hand them the sheet or the screen. Every scale starts at 'not rated': the "
            "subject moves each one. The next block starts once this is saved, or marked "
            "declined."
        )
        scores = {
            k: st.select_slider(text, TLX_STEPS, value=NOT_RATED, key=f"{form}-{k}") for k, text in TLX_SCALES.items()
        }
        why = st.text_input(
            "If the subject declines: why (optional; never a name)", key=f"{form}-reason", max_chars=200
        )
        c = st.columns(2)
        save = c[0].form_submit_button("Save the questionnaire", type="primary")
        decline = c[1].form_submit_button("The subject declines this questionnaire")
    if save:
        unrated = [k for k, v in scores.items() if v == NOT_RATED]
        if unrated:
            st.error(
                f"Not saved: {', '.join(unrated)} still 'not rated'. The subject rates "
                "every scale, or mark the questionnaire declined."
            )
        else:
            try:
                store.add_questionnaire(
                    subject, stage, condition, {k: float(v) for k, v in scores.items()}, study=study
                )
            except ValueError as e:
                st.error(str(e))
            else:
                flash(f"NASA-TLX of {stage} · {condition} saved.")
                st.rerun()
    if decline:
        try:
            store.decline_questionnaire(subject, stage, condition, study=study, reason=why.strip() or None)
        except ValueError as e:
            st.error(str(e))
        else:
            flash(f"NASA-TLX of {stage} · {condition} recorded as declined.", "info")
            st.rerun()

with st.expander("Plan and questionnaires"):
    pos = subject_position(store, study, subject)
    st.dataframe(plan_table(pos), hide_index=True)
    q = questionnaires(store, study, subject)
    if len(q):
        st.dataframe(q, hide_index=True)

with st.expander("Recent episodes"):
    eps = episodes_table(store, study)
    eps = eps[eps["subject"] == subject].tail(12)
    if eps.empty:
        st.caption("No episode yet.")
    else:
        st.dataframe(
            eps[
                [
                    "episode_id",
                    "session",
                    "stage",
                    "block",
                    "condition",
                    "epoch",
                    "phase",
                    "episode",
                    "outcome",
                    "duration_s",
                    "reward",
                    "mean_speed",
                    "mean_force",
                ]
            ].iloc[::-1],
            hide_index=True,
        )

with st.expander("Abort the session (PIN)"):
    pos = subject_position(store, study, subject)
    if pos.status not in ("running", "paused"):
        st.caption(f"{subject} has no running or paused session.")
    else:
        if pos.next is not None and pos.next.stage == "training":
            st.warning(
                "This aborts a training stage: the policy being trained is not stored, and "
                "a new session starts the plan over."
            )
        else:
            st.caption(
                "An aborted session cannot be continued; a new one starts the plan over. "
                "To stop for now, let the block end or press Pause."
            )
        reason = st.text_input("Reason (stored with the session)", key="abort-reason")
        pin = pin_field("abort")
        if st.button("Abort the session", key="abort"):
            if not reason.strip():
                st.error("Give a reason: it is stored with the session.")
            elif pin_ok(ctx, pin):
                try:
                    stored_rig = rig if pos.rig is None else STORE_RIGS.get(pos.rig, rig)
                    run = runner.get_run(study, subject) or runner.ensure_run(
                        study, subject, stored_rig, check_rig=False
                    )
                    run.abort(tab, reason.strip())
                    run.join(10.0)
                except Exception as e:
                    st.error(describe_error(e))
                else:
                    st.session_state.pop(MSG, None)  # an earlier refusal is stale now
                    for key in ("abort-reason", "pin-abort"):
                        st.session_state.pop(key, None)
                    flash(f"{subject}'s session was aborted.", "info")
                    st.rerun()
