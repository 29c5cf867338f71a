"""Settings: the data directory, the study and its protocol file, the experimenter PIN, and the
rig's device checks (`tahsc rig check`)."""

import json
import os
from functools import partial
from pathlib import Path

import pandas as pd
import streamlit as st

from tahsc.protocol.schema import ProtocolError, load_protocol, shipped_protocol
from tahsc.protocol.study import plan_file
from tahsc.study.app_data import RigCheckRun, protocol_blocks, rig_check, rig_check_available
from tahsc.study.app_state import describe_error, flash, pin_ok, unchecked_frame
from tahsc.study.pin import PinError, pin_is_set, set_pin
from tahsc.study.runner import JobStatus, rig_options
from tahsc.study.services import create_study, store_label, study_protocol

f = unchecked_frame()
ctx = f.ctx
st.title("Settings")

# ---- data directory ------------------------------------------------------------------------------
with st.container(border=True):
    st.subheader("Data directory")
    st.caption(
        "Where the study store (study.sqlite), policies, checkpoints, demonstrations, "
        "reports and the PIN file live. Starts as $TAHSC_DATA (default `data/`)."
    )
    here = ctx.data_dir
    busy = [r.subject for r in (f.runner.runs() if f.runner else []) if r.active]
    new = st.text_input("Path", value=str(here), key="data-dir-input")
    target = Path(new.strip()).expanduser() if new.strip() else None
    cols = st.columns(3)
    if target is None:
        st.error("Type the path of a directory.")
    elif target.exists() and not target.is_dir():
        st.error(f"`{target}` is a file, not a directory: choose another path.")
    elif not target.exists():
        st.error(f"The data directory `{target}` does not exist.")
        if cols[0].button(f"Create {target}", key="data-dir-create"):
            try:
                target.mkdir(parents=True)
            except OSError as e:
                st.error(f"Cannot create `{target}`: {e}")
            else:
                ctx.set_data_dir(target)
                flash(f"Created and using `{target}`.")
                st.rerun()
    elif target != here:
        if cols[0].button("Use this directory", key="data-dir-use", type="primary", disabled=bool(busy)):
            ctx.set_data_dir(target)
            flash(f"Using the data directory `{target}`.")
            st.rerun()
        if busy:
            st.warning(f"Sessions run in `{here}` ({', '.join(busy)}): pause them first.")
    else:
        has_store = (here / "study.sqlite").exists()
        st.success(f"Using `{here.resolve()}`" + ("" if has_store else " (no study store yet: it is created now)"))

if f.runner is None:
    if ctx.data_dir.is_dir():
        try:
            ctx.runner()
        except Exception as e:
            st.error(f"Cannot open the study store in `{ctx.data_dir}`: {describe_error(e)}")
    st.stop()
runner = f.runner
store = runner.store
st.caption(f"The study's rows: {store_label(store)}" + ("" if store.db_file is not None else " (from $TAHSC_DB_URL)"))

# ---- study and protocol ------------------------------------------------------------------------
with st.container(border=True):
    st.subheader("Study")
    studies = [s["name"] for s in store.list_studies()]
    if studies:
        pick = st.selectbox(
            "Current study",
            studies,
            index=studies.index(f.study) if f.study in studies else len(studies) - 1,
            key="study-pick",
        )
        if pick != ctx.study:
            ctx.study = pick
            st.rerun()
        try:
            protocol, seed = study_protocol(store, pick)
        except ProtocolError as e:
            st.error(str(e))
        else:
            st.caption(
                f"Protocol `{protocol.name}`: {protocol.description or 'no description'} "
                f"· seed {seed} · Subject 0 (trains policy-zero): "
                f"{protocol.policy_zero.subject}"
            )
            st.dataframe(protocol_blocks(protocol), hide_index=True)
            with st.expander("Protocol file (as stored with the study)"):
                st.code(store.get_study(pick)["protocol_toml"], language="toml")
    else:
        st.info("No study yet: create one from a protocol file below.")

    st.markdown("**Create a study from a protocol file**")
    source = st.radio(
        "Protocol",
        ["shipped", "path", "upload"],
        horizontal=True,
        key="proto-src",
        format_func={"shipped": "A shipped protocol", "path": "A file on this computer", "upload": "Upload a file"}.get,
    )
    path: Path | None = None
    if source == "shipped":
        name = st.selectbox(
            "Shipped protocol",
            ["quick", "paper"],
            key="proto-shipped",
            help="quick: the paper's stages with few epochs (a smoke run); paper: the paper's protocol.",
        )
        path = shipped_protocol(name)
    elif source == "path":
        typed = st.text_input("Protocol file (.toml)", key="proto-path", placeholder="protocol/protocols/paper.toml")
        path = Path(typed.strip()).expanduser() if typed.strip() else None
    else:
        up = st.file_uploader("Protocol file (.toml)", type=["toml"], key="proto-upload")
        if up is not None:
            path = ctx.data_dir / "protocols" / Path(up.name).name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(up.getvalue())
    new_protocol = None
    if path is not None:
        try:
            new_protocol = load_protocol(path)
        except ProtocolError as e:
            st.error(
                "The protocol file has errors; nothing was created:\n\n"
                + "\n".join(f"- `{line}`" for line in str(e).splitlines())
            )
        else:
            st.caption(f"`{path}` is valid: {new_protocol.description or new_protocol.name}")
    c = st.columns(2)
    study_name = c[0].text_input(
        "Study name", key="new-study-name", placeholder=new_protocol.name if new_protocol else "the protocol's name"
    )
    seed_text = c[1].text_input(
        "Seed", key="new-study-seed", placeholder=str(new_protocol.seed) if new_protocol else "the protocol's"
    )
    # the button is disabled without a valid protocol file (a protocol was loaded from `path`)
    created = st.button("Create the study", key="create-study", type="primary", disabled=new_protocol is None)
    if created and new_protocol is not None and path is not None:
        wanted = study_name.strip() or new_protocol.name
        try:
            new_seed = int(seed_text) if seed_text.strip() else None
            if wanted and plan_file(ctx.data_dir, wanted).exists():
                raise ValueError(
                    f"This data directory already holds the study {wanted!r}: pick "
                    "it above as the current study, or give the new one another "
                    "name."
                )
            plan = create_study(store, path, 0, seed=new_seed, study=study_name.strip() or None)
        except ValueError as e:
            st.error(
                describe_error(e)
                if "invalid literal" not in str(e)
                else f"The seed must be a whole number >= 0, got {seed_text!r}."
            )
        else:
            ctx.study = plan["study"]
            flash(
                f"Created study {plan['study']!r} with Subject 0 ({plan['subjects'][0]}), who "
                "trains policy-zero. On the Subjects page: record Subject 0's consent (at the "
                "real rig they are a person too), then register the other subjects."
            )
            st.rerun()

# ---- PIN -------------------------------------------------------------------------------------------
with st.container(border=True):
    st.subheader("Experimenter PIN")
    st.caption(
        "Asked before destructive actions (abort a session, overwrite policy-zero). "
        f"Stored salted and hashed (scrypt) in `{ctx.data_dir / 'app-pin.json'}`."
    )
    with st.form("pin-form", clear_on_submit=True):
        old = st.text_input("Current PIN", type="password", key="pin-old", disabled=not pin_is_set(ctx.data_dir))
        a = st.text_input("New PIN (at least 4 characters)", type="password", key="pin-new-a")
        b = st.text_input("The new PIN again", type="password", key="pin-new-b")
        if st.form_submit_button("Change the PIN" if pin_is_set(ctx.data_dir) else "Set the PIN"):
            if a != b:
                st.error("The two new PINs differ.")
            elif pin_is_set(ctx.data_dir) and not pin_ok(ctx, old):
                pass
            else:
                try:
                    set_pin(ctx.data_dir, a, old_pin=old or None)
                except PinError as e:
                    st.error(str(e))
                else:
                    st.success("PIN saved.")
if not pin_is_set(ctx.data_dir):
    st.warning("No PIN is set for this data directory yet: set one above (the other pages ask for it first).")

# ---- rig and devices -------------------------------------------------------------------------
with st.container(border=True):
    st.subheader("Rig and device checks")
    st.caption(
        "The rigs a session can run on here. The real rig is configured by the "
        "environment the app was started in: `TAHSC_DOBOT_PORT` (default /dev/ttyUSB0), "
        "`TAHSC_LIBHD` (else the system's libHD.so), `TAHSC_CAMERA` (index or /dev/videoN; "
        "default: no camera). Availability is a presence check; the check below opens the "
        "devices."
    )
    st.dataframe(
        pd.DataFrame([{"rig": o.name, "available": o.available, "note": o.note} for o in rig_options()]),
        hide_index=True,
    )
    if not rig_check_available():
        st.info("This build has no `tahsc rig check` (study.rig_cmds); device checks are not available.")
    else:
        st.caption(
            "Runs `tahsc rig check` in a child process: finds the Touch, the Dobot and "
            "the webcam, reports their limits, times a short loop (moves nothing)."
        )
        dc = st.columns(3)
        kind = dc[0].radio("Rig", ["emulated", "real"], key="check-kind", horizontal=True)
        port = dc[1].text_input("Dobot port", "/dev/ttyUSB0", key="check-port", disabled=kind != "real")
        camera = dc[2].text_input("Camera (index or /dev/videoN; empty: none)", "", key="check-camera")
        job_name = f"rig-check-{kind}"
        job = runner.job(job_name)
        if st.button("Check the devices", key="check-run", disabled=job is not None and job.running):
            runner.submit(job_name, partial(rig_check, kind, port=port, camera=camera or None))
            st.rerun()

        @st.fragment(run_every=1.0 if job is not None and job.running else None)
        def _check_result() -> None:
            job = runner.job(job_name)
            if job is None:
                return
            if job.running:
                st.info("Checking the devices…")
                return
            if job.status == JobStatus.FAILED:
                st.error(job.error)
                return
            result = job.result
            assert isinstance(result, RigCheckRun)  # what a rig-check job returns (submitted above)
            report = result.report
            if report is None:
                st.error(f"`{result.command}` exited with {result.returncode}:")
                st.code(result.output or "(no output)")
                return
            (st.success if report.get("ok") else st.error)(f"{kind} rig: {'OK' if report.get('ok') else 'NOT READY'}")
            rows = [
                {
                    "device": d.get("name"),
                    "found": d.get("found"),
                    "required": d.get("required"),
                    "message": d.get("message"),
                }
                for d in report.get("devices", [])
            ]
            st.dataframe(pd.DataFrame(rows), hide_index=True)
            with st.expander("Full report"):
                st.code(json.dumps(report, indent=2, default=str), language="json")

        _check_result()

with st.container(border=True):
    st.subheader("About this app")
    address = st.get_option("server.address") or "(all interfaces!)"
    st.caption(
        f"Listening on {address}:{st.get_option('server.port')} (localhost only by "
        ".streamlit/config.toml; reach it from elsewhere through an SSH tunnel). "
        f"Process {os.getpid()}."
    )
