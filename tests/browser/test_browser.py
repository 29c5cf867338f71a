"""The app in a real browser: `streamlit run study/app.py` on a free port of 127.0.0.1 with a
fresh data directory, driven by Debian's Chromium through Playwright. Clicks through the first
start (PIN), creating the study, registering a subject, and Subject 0's first episodes with
their outcome buttons (live view, then the verdict), then the training with auto-label, the
Policies and Analysis pages, and an unknown address landing on the start page. Saves a screenshot of each page in tests_output/browser/ (or
$TAHSC_TEST_OUTPUT).

Needs /usr/bin/chromium (tests/browser/ensure_browser.sh installs it) and the `playwright`
python package; never `playwright install`."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
PIN = "2468"

if not Path(CHROMIUM).exists():
    pytest.skip(
        f"{CHROMIUM} is missing: run tests/browser/ensure_browser.sh (apt-get install "
        "chromium) to run the browser test",
        allow_module_level=True,
    )
sync_api = pytest.importorskip(
    "playwright.sync_api",
    reason="the playwright python package is not installed (pip install playwright; no `playwright install`)",
)
sys.path.insert(0, str(ROOT / "tests"))
from app_kit import APP_TINY  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    # episodes of about 2 s at the real-time pace, so the live view is seen
    (tmp_path / "apptiny.toml").write_text(APP_TINY.replace("duration_scale = 0.5", "duration_scale = 1.0"))
    port = _free_port()
    env = dict(os.environ, TAHSC_DATA=str(data), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    log = open(tmp_path / "streamlit.log", "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "streamlit",
            "run",
            "study/app.py",
            "--server.port",
            str(port),
            "--server.address",
            "127.0.0.1",
            "--server.headless",
            "true",
        ],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            try:
                with urllib.request.urlopen(f"{url}/_stcore/health", timeout=2) as r:
                    if r.read().strip() == b"ok":
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() - t0 > 60:
                log.flush()
                pytest.fail("streamlit did not start:\n" + (tmp_path / "streamlit.log").read_text())
            time.sleep(0.3)
        yield {"url": url, "data": data, "protocol": tmp_path / "apptiny.toml"}
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        # shown by pytest only when the test failed (captured output): the app's own log
        print(
            "streamlit.log, last 80 lines:\n" + "\n".join((tmp_path / "streamlit.log").read_text().splitlines()[-80:])
        )


def _failure_evidence(page: Any, shots: Path) -> None:
    """A screenshot and the page's text at the moment a step failed."""
    try:
        page.screenshot(path=str(shots / "failure.png"))
        print("page text at the failure:\n" + page.inner_text("body")[-4000:])
    except Exception as e:  # the page itself may be gone
        print(f"no page evidence: {e}")


@pytest.fixture
def shots() -> Path:
    out = Path(os.environ.get("TAHSC_TEST_OUTPUT", ROOT / "tests_output")) / "browser"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return out


def test_browser(server, shots):
    from tahsc.subjects import Store

    url = server["url"]
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1440, "height": 1800})
        page.set_default_timeout(60_000)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))

        def text(t: str):
            return page.get_by_text(t, exact=False).first

        def button(name: str):
            return page.get_by_role("button", name=name, exact=False).first

        def settle() -> None:  # Streamlit is done when its status widget is gone
            page.wait_for_timeout(300)
            page.wait_for_function("!document.querySelector('[data-testid=\"stStatusWidget\"]')")
            page.wait_for_timeout(200)

        def shot(name: str) -> None:
            settle()
            page.screenshot(path=str(shots / f"{name}.png"))

        def go(title: str) -> None:
            page.get_by_test_id("stSidebarNav").get_by_text(title, exact=True).click()
            page.get_by_role("heading", name=title).first.wait_for()
            settle()

        def fill(label: str, value: str) -> None:
            box = page.get_by_label(label, exact=True)
            box.fill(value)
            box.press("Enter")
            settle()

        try:
            page.goto(url)
            # first start: the PIN
            text("First start: set the experimenter PIN").wait_for()
            estop = button("EMERGENCY STOP")
            estop.wait_for(state="visible")  # the sidebar may render after the page's first text
            assert estop.is_visible()
            shot("01-first-start")
            page.get_by_label("New PIN (at least 4 characters)").fill(PIN)
            page.get_by_label("The same PIN again").fill(PIN)
            button("Set the PIN").click()
            text("holds no study yet").wait_for()

            # Settings: a protocol with an error is refused, then the study is created
            go("Settings")
            text("A file on this computer").click()
            settle()
            bad = server["protocol"].with_name("bad.toml")
            bad.write_text(APP_TINY.replace('name = "pre"', 'name = "pree"'))
            fill("Protocol file (.toml)", str(bad))
            text("The protocol file has errors").wait_for()
            shot("02-settings-bad-protocol")
            fill("Protocol file (.toml)", str(server["protocol"]))
            text("is valid").wait_for()
            button("Create the study").click()
            text("Created study 'apptiny'").wait_for()
            shot("03-settings")

            # Subjects: register S01 (generated code), with consent
            go("Subjects")
            fill("Subject code", "not a code!")
            text("refused").wait_for()
            fill("Subject code", "")
            text("Consent form signed").click()
            settle()
            button("Register").click()
            text("Registered subject S01").wait_for()
            shot("04-subjects")

            # Session: Subject 0's first block; each episode waits for its outcome button
            go("Session")
            button("Start the block: familiarization · none").click()
            text("Episode in progress").wait_for()
            page.wait_for_timeout(300)
            page.screenshot(path=str(shots / "05-session-live.png"))
            for k in range(2):
                text("How did the episode go?").wait_for()
                if k == 0:
                    shot("06-session-outcome")
                button("Successful").click()
                text("How did the episode go?").wait_for(state="hidden")  # the next one runs
            text("Block done").wait_for()
            shot("07-session-block-done")
            with Store.open(server["data"]) as store:
                outcomes = [e for e in store.list_sessions("S00", study="apptiny")]
            assert len(outcomes) == 1 and outcomes[0]["status"] == "paused"

            # the training block with auto-label, so there is a policy to show
            page.get_by_text("Auto-label (simulator)").click()
            settle()
            button("Start the block: training · own").click()
            text("S00 has finished the protocol.").wait_for()
            shot("08-session-finished")

            go("Policies")
            text("This policy is the study's policy-zero.").wait_for()
            shot("09-policies")

            go("Analysis")
            button("Build the report").click()
            page.get_by_role("button", name="Report (HTML)").wait_for(timeout=120_000)
            shot("10-analysis")

            go("Settings")
            shot("11-settings-study")
            estop = button("EMERGENCY STOP")
            estop.wait_for(state="visible")  # the sidebar may render after the page's first text
            assert estop.is_visible()

            # an address the app has no page for (the start page's name typed by hand, a typo)
            # lands on the start page, without Streamlit's "Page not found" dialog
            for address in ("/session", "/no-such-page"):
                page.goto(url + address)
                page.get_by_role("heading", name="Session").first.wait_for()
                settle()
                assert page.get_by_text("Page not found").count() == 0, address
        except Exception:  # what the page and the app showed, for the failure report
            _failure_evidence(page, shots)
            raise
        browser.close()

    assert not errors, errors
    with Store.open(server["data"]) as store:
        from tahsc.subjects.tables import episodes_table

        e = episodes_table(store, "apptiny")
    assert list(e.stage[:2]) == ["familiarization"] * 2 and set(e.outcome[:2]) == {"successful"}
    assert len(list(shots.glob("*.png"))) == 11
