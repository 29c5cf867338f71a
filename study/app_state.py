"""What every page of the app shares: the process-wide `AppContext` (held by `st.cache_resource`,
so every tab and every rerun sees the same runner), the sidebar with the emergency stop, the
checks every page needs before it draws anything (data directory, store, PIN, study), and the
PIN field of destructive actions."""

from __future__ import annotations

import logging
import os
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import streamlit as st

from tahsc.study.pin import PinError, check_pin, pin_is_set, set_pin
from tahsc.study.runner import AppContext, JobStatus, Runner, operator_message
from tahsc.subjects import Store

log = logging.getLogger("tahsc.app")
DEFAULT_DATA = "data"
SETTINGS_PAGE = "app_pages/settings.py"
ESTOP_CSS = """<style>
.st-key-estop button {background:#c62828; color:#fff; border:2px solid #8e0000;
  font-weight:800; font-size:1.15rem; min-height:3.4rem; letter-spacing:.03em}
.st-key-estop button:hover {background:#b71c1c; color:#fff; border-color:#5f0000}
</style>"""


@st.cache_resource(show_spinner=False)
def _context(data_dir: str, create: bool) -> AppContext:
    path = Path(data_dir).expanduser().resolve()
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return AppContext(path)


def context() -> AppContext:
    """The app's process-wide state. Its data directory starts as $TAHSC_DATA; without it, as
    `data/` (created if missing: a first `make app` then goes straight to setting the PIN). A
    directory named in $TAHSC_DATA that does not exist is reported, not created."""
    named = os.environ.get("TAHSC_DATA")
    return _context(named or DEFAULT_DATA, not named)


def tab_id() -> str:
    """This browser tab's id (a refresh is a new tab)."""
    if "_tab_id" not in st.session_state:
        st.session_state["_tab_id"] = uuid.uuid4().hex
    tab: str = st.session_state["_tab_id"]
    return tab


# ---- errors: said on the page, never as a traceback ------------------------------------------------
def describe_error(e: BaseException) -> str:
    """The operator's words for an error: the message of one the app expects (they name what is
    wrong and what to do), a damaged store said without command-line advice, and anything else
    as an unexpected problem (never a class name; the details go to the app's log)."""
    return operator_message(e)


def land_unknown_addresses_on_the_start_page(known: set[str]) -> None:
    """An address the app has no page for (a bookmark, `/session` typed by hand, a typo) opens
    the start page instead of Streamlit's "Page not found" dialog. Relies on Streamlit's page
    manager (1.4x-1.6x); where that is not there, Streamlit's own fallback stays."""
    try:
        from streamlit.runtime.scriptrunner import get_script_run_ctx

        script = get_script_run_ctx()
        if script is None:  # not inside a script run (a bare import): nothing to redirect
            return
        manager = script.pages_manager
        name = manager.intended_page_name
        if name and name not in known and not manager.intended_page_script_hash:
            manager.set_script_intent("", "")
    except Exception:  # another Streamlit: its own "Page not found", then the start page
        log.debug("could not redirect an unknown address", exc_info=True)


def show_error(e: BaseException, what: str = "This page failed") -> None:
    log.error("%s", what, exc_info=e)
    st.error(f"{what}: {describe_error(e)}  \n(The details are in the app's log.)")


# ---- messages that survive one rerun ------------------------------------------------------------
def flash(message: str, kind: str = "success") -> None:
    st.session_state.setdefault("_flash", []).append((kind, message))


def show_flash() -> None:
    for kind, message in st.session_state.pop("_flash", []):
        getattr(st, kind)(message)


# ---- the frame of every page --------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """What a page works on once `frame()`'s checks passed: the store opened, a PIN is set, the
    current study exists."""

    ctx: AppContext
    runner: Runner
    study: str

    @property
    def store(self) -> Store:
        return self.runner.store

    @property
    def data_dir(self) -> Path:
        return self.ctx.data_dir


@dataclass(frozen=True)
class UncheckedFrame:
    """What Settings works on (`unchecked_frame()`): the runner and the study when the data
    directory's store opens and holds one, else None (Settings is where that is fixed)."""

    ctx: AppContext
    runner: Runner | None
    study: str | None


def _estop() -> None:
    n = context().emergency_stop()
    flash(
        f"EMERGENCY STOP: {n} running session(s) stopped; the episode in progress is recorded "
        "as failed and repeated later. Release the e-stop before starting again.",
        "error",
    )


def _release_estop() -> None:
    context().release_estop()
    flash("E-stop released.", "info")


def sidebar(ctx: AppContext) -> None:
    """The emergency stop (always first, on every page), the latch, and what runs."""
    with st.sidebar:
        st.html(ESTOP_CSS)
        st.button(
            "EMERGENCY STOP",
            key="estop",
            on_click=_estop,
            width="stretch",
            help="Stops every running episode now (force off, arm stopped) and pauses the "
            "sessions. Latched until released.",
        )
        latched = ctx.estop_at()
        if latched is not None:
            st.error(f"E-stop latched since {latched.astimezone():%H:%M:%S}.")
            st.button("Release e-stop", key="estop-release", on_click=_release_estop)
        st.caption(f"Data: `{ctx.data_dir}`  \nStudy: `{ctx.study or '-'}`")
        for runner in ctx.all_runners():
            for run in runner.runs():
                if run.active or run.phase in ("awaiting_label", "stopping"):
                    st.caption(f"▶ {run.subject}: {run.phase.replace('_', ' ')}")


def _first_start_pin(ctx: AppContext) -> None:
    st.subheader("First start: set the experimenter PIN")
    st.write(
        "The app asks for this PIN before destructive actions: aborting a session, "
        "replacing policy-zero. It is stored salted and hashed (scrypt) in "
        f"`{ctx.data_dir / 'app-pin.json'}`, never in clear."
    )
    with st.form("first-pin"):
        a = st.text_input("New PIN (at least 4 characters)", type="password", key="first-pin-a")
        b = st.text_input("The same PIN again", type="password", key="first-pin-b")
        if st.form_submit_button("Set the PIN", type="primary"):
            if a != b:
                st.error("The two PINs differ; type the same PIN twice.")
            else:
                try:
                    set_pin(ctx.data_dir, a)
                except PinError as e:
                    st.error(str(e))
                else:
                    flash("PIN set. Keep it with the study's documents.")
                    st.rerun()


def _frame_start() -> AppContext:
    """The sidebar and the flash messages every page starts with."""
    ctx = context()
    try:
        _pick_study(ctx, ctx.runner() if ctx.data_dir.is_dir() else None)
    except Exception:
        pass  # said below, in the page
    sidebar(ctx)
    show_flash()
    return ctx


def unchecked_frame() -> UncheckedFrame:
    """Draw the sidebar; no check stops the page (Settings: where a missing data directory, a
    store that does not open or a missing study is put right)."""
    ctx = _frame_start()
    runner = None
    try:
        runner = ctx.runner() if ctx.data_dir.is_dir() else None
    except Exception:
        runner = None
    return UncheckedFrame(ctx, runner, _pick_study(ctx, runner))


def frame() -> Frame:
    """Draw the sidebar and check, in order: the data directory exists, the store opens, a PIN
    is set, a study exists. A failed check shows what is wrong and stops the page."""
    ctx = _frame_start()
    if not ctx.data_dir.is_dir():
        what = "is a file, not a directory" if ctx.data_dir.exists() else "does not exist"
        st.error(
            f"The data directory `{ctx.data_dir}` {what}. Choose another one, or create "
            "it, in Settings (or start the app with TAHSC_DATA=/path/to/data)."
        )
        st.page_link(SETTINGS_PAGE, label="Go to Settings", icon=":material/settings:")
        st.stop()
    try:
        runner = ctx.runner()
    except Exception as e:  # a schema from another version, a locked or damaged database
        log.error("cannot open the store in %s", ctx.data_dir, exc_info=e)
        st.error(f"Cannot open the study store in `{ctx.data_dir}`: {describe_error(e)}")
        st.page_link(SETTINGS_PAGE, label="Go to Settings", icon=":material/settings:")
        st.stop()
    if not pin_is_set(ctx.data_dir):
        _first_start_pin(ctx)
        st.stop()
    study = _pick_study(ctx, runner)
    if study is None:
        st.info("This data directory holds no study yet: create one from a protocol file in Settings.")
        st.page_link(SETTINGS_PAGE, label="Go to Settings", icon=":material/settings:")
        st.stop()
    return Frame(ctx, runner, study)


def _pick_study(ctx: AppContext, runner: Runner | None) -> str | None:
    if runner is None:
        return None
    names = [s["name"] for s in runner.store.list_studies()]
    if ctx.study not in names:
        ctx.study = names[-1] if names else None
    return ctx.study


# ---- the PIN of destructive actions ---------------------------------------------------------------
def pin_field(key: str, label: str = "Experimenter PIN") -> str:
    return st.text_input(label, type="password", key=f"pin-{key}")


def pin_ok(ctx: AppContext, pin: str) -> bool:
    """Check the PIN, saying why not on the page."""
    try:
        if check_pin(ctx.data_dir, pin):
            return True
    except PinError as e:
        st.error(str(e))
        return False
    st.error("Wrong PIN: nothing was changed." if pin else "Type the experimenter PIN first.")
    return False


# ---- background jobs ------------------------------------------------------------------------------
def job_status(runner: Runner, name: str, what: str) -> None:
    """Show a runner job's state, polling while it runs; a full rerun when it ends, so the page
    shows what it made."""
    job = runner.job(name)
    running = job is not None and job.running

    def _poll() -> None:
        job = runner.job(name)
        if job is not None and job.running:
            st.info(f"{what} (started {job.started_at.astimezone():%H:%M:%S})…")
        elif job is not None and job.status == JobStatus.FAILED:
            st.error(f"{what} failed: {job.error}")
        if running and (job is None or not job.running):
            st.rerun(scope="app")

    st.fragment(_poll, run_every=1.0 if running else None)()


def utc_stamp(when: datetime | None = None) -> str:
    return (when or datetime.now(UTC)).astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


__all__ = [
    "Frame",
    "UncheckedFrame",
    "context",
    "describe_error",
    "flash",
    "frame",
    "job_status",
    "land_unknown_addresses_on_the_start_page",
    "pin_field",
    "pin_ok",
    "show_error",
    "show_flash",
    "tab_id",
    "unchecked_frame",
    "utc_stamp",
]
