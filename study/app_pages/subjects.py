"""Subjects: register a pseudonymous subject (generated or typed code, consent, optional
demographics), list every subject with their progress through the protocol, and withdraw a
subject's consent (all their data deleted, behind the PIN and a confirmation)."""

from datetime import UTC, datetime

import streamlit as st

from tahsc.study.app_data import AGE_BANDS, subjects_overview
from tahsc.study.app_state import flash, frame, pin_field, pin_ok, utc_stamp
from tahsc.study.services import withdraw_subject
from tahsc.subjects import next_subject_code, validate_subject_code

NOT_GIVEN = "(not given)"

f = frame()
store, study, ctx = f.store, f.study, f.ctx
st.title("Subjects")
st.caption(
    f"Study `{study}`. Codes are pseudonyms: never enter a name. The store has no name "
    "field; the key between codes and people stays on paper, with the consent forms."
)

existing = [s["code"] for s in store.list_subjects(study)]
withdrawn = sorted(store.withdrawn_codes(study))
generated = next_subject_code([*existing, *withdrawn])


def _register() -> None:
    state = st.session_state
    code = state["reg-code"].strip() or None
    if not state["reg-consent"]:
        state["reg-error"] = (
            "Tick the consent box first: a subject is registered only after they have signed the consent form."
        )
        return
    pick = lambda key: None if state[key] == NOT_GIVEN else state[key]  # noqa: E731
    try:
        made = store.add_subject(
            study,
            code,
            age_band=pick("reg-age"),
            handedness=pick("reg-hand"),
            sex=pick("reg-sex"),
            consent_at=datetime.now(UTC),
        )
    except ValueError as e:
        state["reg-error"] = str(e)
        return
    state["reg-error"] = None
    for key, value in (
        ("reg-code", ""),
        ("reg-consent", False),
        ("reg-age", NOT_GIVEN),
        ("reg-hand", NOT_GIVEN),
        ("reg-sex", NOT_GIVEN),
    ):
        state[key] = value
    flash(f"Registered subject {made}; consent recorded at {utc_stamp()}.")


with st.container(border=True):
    st.subheader("Register a subject")
    left, right = st.columns(2)
    with left:
        typed = st.text_input(
            "Subject code",
            key="reg-code",
            max_chars=16,
            placeholder=f"leave empty to generate {generated}",
            help="1-16 letters, digits, '_' or '-'; e.g. S07 or P-12.",
        )
        if typed.strip():
            try:
                validate_subject_code(typed.strip())
                if typed.strip() in existing:
                    st.error(f"Subject {typed.strip()!r} already exists in study {study!r}.")
                elif typed.strip() in withdrawn:
                    st.error(
                        f"Code {typed.strip()!r} belonged to a subject who withdrew; a withdrawn code is never reused."
                    )
            except ValueError as e:
                st.error(str(e))
        else:
            st.caption(f"The next generated code is **{generated}**.")
        st.checkbox(
            "Consent form signed",
            key="reg-consent",
            help="The subject has read the information sheet and signed the consent "
            "form. The time you register is stored as the consent time.",
        )
    with right:
        st.selectbox("Age band", [NOT_GIVEN, *AGE_BANDS], key="reg-age")
        st.selectbox("Handedness", [NOT_GIVEN, "right", "left", "ambidextrous"], key="reg-hand")
        st.selectbox("Sex", [NOT_GIVEN, "female", "male", "other", "undisclosed"], key="reg-sex")
    st.button("Register", type="primary", key="reg-submit", on_click=_register)
    if st.session_state.get("reg-error"):
        st.error(st.session_state.pop("reg-error"))

no_consent = [s["code"] for s in store.list_subjects(study) if s["consent_at"] is None]
if no_consent:
    with st.container(border=True):
        st.subheader("Record consent")
        st.caption(
            "Subjects registered without a consent time: Subject 0, whom the study was "
            "created with, is a person at the real rig too. Record their consent once "
            "they have signed the form; a session at the real rig waits for it."
        )
        c = st.columns([1, 2, 1])
        who = c[0].selectbox("Subject", no_consent, key="consent-subject")
        signed = c[1].checkbox("Consent form signed", key="consent-signed")
        if c[2].button("Record consent", key="consent-record"):
            if not signed:
                st.error("Tick the consent box first: consent is recorded only once the form is signed.")
            else:
                try:
                    store.record_consent(study, who, datetime.now(UTC))
                except ValueError as e:
                    st.error(str(e))
                else:
                    st.session_state.pop("consent-signed", None)
                    flash(f"Consent of {who} recorded at {utc_stamp()}.")
                    st.rerun()

st.subheader("Subjects and their progress")
table = subjects_overview(store, study)
if table.empty:
    st.info("No subject yet.")
else:
    st.dataframe(
        table,
        hide_index=True,
        column_config={
            "progress": st.column_config.ProgressColumn("progress", min_value=0.0, max_value=1.0, format="percent"),
            "consent_at": st.column_config.TextColumn("consent"),
        },
    )
    st.caption(
        "Progress counts the episode slots of the subject's plan (failed episodes are "
        "repeated and not counted). Open a subject's session on the Session page."
    )

with st.container(border=True):
    st.subheader("Withdraw consent")
    st.caption(
        "A subject may withdraw at any time. Everything recorded for them is deleted: "
        "sessions, episodes, samples, NASA-TLX, policies, checkpoints, demonstrations and "
        "task images. Only the code, the time and the reason stay, so the code is never "
        "given again. Refused while a session of theirs runs, or while other subjects' "
        "data depend on their policies (Subject 0's policy-zero)."
    )
    if withdrawn:
        st.caption(f"Withdrawn so far: {len(withdrawn)} ({', '.join(withdrawn)}).")
    if not existing:
        st.info("No subject to withdraw.")
    else:
        who = st.selectbox(
            "Subject", existing, key="wd-subject", index=None, placeholder="pick the subject who withdraws"
        )
        reason = st.text_input("Reason (optional; never a name)", key="wd-reason", max_chars=200)
        sure = st.checkbox("Delete all of this subject's data for good", key="wd-confirm")
        pin = pin_field("withdraw")
        withdraw = st.button("Withdraw consent", key="wd-submit", type="primary", disabled=who is None)
        if withdraw and who is not None:  # the button is disabled until a subject is picked
            if not sure:
                st.error("Tick the confirmation first: nothing was deleted.")
            elif pin_ok(ctx, pin):
                try:
                    report = withdraw_subject(store, study, who, reason or None)
                except (ValueError, RuntimeError) as e:  # refusals: StoreError is a RuntimeError
                    st.error(str(e))
                else:
                    n = sum(v for k, v in report["deleted"].items() if k != "subjects")
                    flash(
                        f"Subject {who} withdrew: {n} rows and {len(report['files'])} files "
                        "deleted; the code is kept as withdrawn."
                    )
                    for key in ("wd-subject", "wd-reason", "wd-confirm", "pin-withdraw"):
                        st.session_state.pop(key, None)
                    st.rerun()
