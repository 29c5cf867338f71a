"""Shared pieces of the app's tests (tests/test_app_*.py): a tiny protocol, a data directory with
Subject 0 done (policy-zero in the store), and helpers that drive streamlit's AppTest."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from protocol_kit import PAPER_STAGES, protocol_toml

from tahsc.protocol.engine import SubjectEngine
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import create_simulated_study, make_participant, run_simulated_study
from tahsc.study.pin import set_pin
from tahsc.subjects import Store

ROOT = Path(__file__).resolve().parents[1]
APP = str(ROOT / "study" / "app.py")
PIN = "2468"

# Subject 0: familiarization 2 + training 2 + testing 2 = 6 episodes; a subject: 2 + pre 4 +
# training 4 + post 4 = 14. Small networks, so the training updates take milliseconds.
APP_TINY = protocol_toml(
    "apptiny",
    1,
    stages=(PAPER_STAGES[0], ("training", None, (("own", 1, 1),)), PAPER_STAGES[2]),
    demos_per_direction=2,
    calibration_episodes=1,
    small_networks=True,
)


def write_protocol(folder: Path, text: str = APP_TINY, name: str = "apptiny.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text)
    return path


def new_data_dir(root: Path, *, pin: bool = True, study: bool = True) -> Path:
    """A data directory with the PIN set and the tiny study created (Subject 0 not run)."""
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    if pin:
        set_pin(data, PIN)
    if study:
        create_simulated_study(data, write_protocol(root), 0)
    return data


@pytest.fixture(scope="session")
def s00_done(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A data directory where Subject 0 has finished (policy-zero is stored and marked) and S01
    is registered: made once with the CLI's engine loop, copied by `copy_of`."""
    torch.set_num_threads(1)
    data = new_data_dir(tmp_path_factory.mktemp("s00"))
    run_simulated_study(data)
    with Store.open(data) as store:
        store.add_subject("apptiny", "S01")
    return data


@pytest.fixture(scope="session")
def study_done(s00_done: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`s00_done` with S01 through the whole protocol too (the simulator labels), and S01's
    NASA-TLX of each test cell: two policies, test results under both."""
    data = copy_of(s00_done, tmp_path_factory.mktemp("study"))
    with Store.open(data) as store:
        row = store.get_study("apptiny")
        protocol = parse_protocol(row["protocol_toml"])
        engine = SubjectEngine(store, "apptiny", "S01", make_participant(protocol, int(row["seed"]), "S01"))
        assert engine.run() == "finished"
        for k, (stage, condition) in enumerate(
            [("pre", "none"), ("pre", "policy-zero"), ("post", "none"), ("post", "own")]
        ):
            store.add_questionnaire(
                "S01",
                stage,
                condition,
                {s: 20.0 + 5 * k for s in ("mental", "physical", "temporal", "performance", "effort", "frustration")},
                study="apptiny",
            )
    return data


class Downloads(dict):
    """What the app's st.download_button widgets would serve, by file name (recorded from
    AppTest's media storage)."""


@pytest.fixture
def downloads(monkeypatch: pytest.MonkeyPatch) -> Downloads:
    import streamlit.testing.v1.app_test as app_test
    from streamlit.runtime.memory_media_file_storage import MemoryMediaFileStorage

    seen = Downloads()

    class Recording(MemoryMediaFileStorage):
        def load_and_get_id(self, path_or_data, mimetype, kind, filename=None):  # noqa: ANN001
            file_id = super().load_and_get_id(path_or_data, mimetype, kind, filename)
            if filename:
                seen[filename] = self._files_by_id[file_id].content
            return file_id

    monkeypatch.setattr(app_test, "MemoryMediaFileStorage", Recording)
    return seen


def copy_of(data: Path, dest: Path) -> Path:
    out = dest / "data"
    shutil.copytree(data, out)
    return out


def app(data: Path, monkeypatch: pytest.MonkeyPatch, page: str | None = None):
    """An AppTest of study/app.py on `data` (TAHSC_DATA), run once, on `page` if given."""
    from streamlit.testing.v1 import AppTest

    monkeypatch.setenv("TAHSC_DATA", str(data))
    at = AppTest.from_file(APP, default_timeout=60)
    at.run()
    if page is not None:
        at.switch_page(page).run()
    return at


def labels(at) -> list[str]:
    return [b.label for b in at.button]


def button(at, label: str):
    """The button whose label is `label` (or starts with it)."""
    for b in at.button:
        if b.label == label:
            return b
    for b in at.button:
        if b.label.startswith(label):
            return b
    raise AssertionError(f"no button {label!r}; buttons: {labels(at)}")


def texts(elements) -> list[str]:
    return [e.value for e in elements]


def no_exception(at) -> None:
    """No traceback, and no error the page did not expect (the app's guard turns those into
    an st.error that points to the log)."""
    assert not at.exception, [e.value for e in at.exception]
    unexpected = [e for e in texts(at.error) if "details are in the app's log" in e]
    assert not unexpected, unexpected


def wait_until(at, pred: Callable[[object], bool], timeout: float = 60.0, what: str = "") -> None:
    """Rerun `at` (as the page's polling fragment does) until `pred(at)`."""
    t0 = time.monotonic()
    while True:
        at.run()
        no_exception(at)
        if pred(at):
            return
        if time.monotonic() - t0 > timeout:
            raise AssertionError(
                f"timed out waiting for {what or pred}: buttons {labels(at)}, "
                f"errors {texts(at.error)}, info {texts(at.info)}"
            )
        time.sleep(0.1)


def start_label(at) -> str | None:
    return next((lb for lb in labels(at) if lb.startswith(("Start the block", "Continue the block"))), None)


def awaiting(at) -> bool:
    return "Successful" in labels(at)


def idle_or_awaiting(at) -> bool:
    return awaiting(at) or start_label(at) is not None or any("finished the protocol" in s for s in texts(at.success))


def run_block(at, outcome: str = "Successful", *, max_episodes: int = 40) -> int:
    """Press Start/Continue, then give every episode `outcome` until the block ends. Returns the
    number of episodes labelled."""
    first = start_label(at)
    assert first is not None, labels(at)
    button(at, first).click().run()
    no_exception(at)
    n = 0
    while n < max_episodes:
        wait_until(at, idle_or_awaiting, what="an episode to label or the block's end")
        if not awaiting(at):
            return n
        button(at, outcome).click().run()
        no_exception(at)
        n += 1
    raise AssertionError(f"more than {max_episodes} episodes in one block")


def session_page(data: Path, monkeypatch: pytest.MonkeyPatch, subject: str, *, pace: bool = False):
    at = app(data, monkeypatch)  # Session is the default page
    no_exception(at)
    at.selectbox(key="session-subject").set_value(subject).run()
    at.toggle(key=f"pace-{subject}").set_value(pace).run()
    no_exception(at)
    return at
