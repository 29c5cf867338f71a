"""The Settings page: a protocol file with errors is named field by field and creates nothing; a
valid one creates the study; a missing data directory is said plainly and can be created; the
PIN cannot be changed without the current one; the device check runs `tahsc rig check`."""

from __future__ import annotations

from app_kit import APP_TINY, PIN, app, button, new_data_dir, no_exception, texts, write_protocol

from tahsc.study.pin import check_pin
from tahsc.subjects import Store


def test_protocol_files(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path, study=False)
    at = app(data, monkeypatch, "app_pages/settings.py")
    no_exception(at)
    at.radio(key="proto-src").set_value("path").run()

    bad = write_protocol(
        tmp_path,
        APP_TINY.replace("epochs = 1\n  test_every = 1", "epochs = 0\n  test_every = 1").replace(
            'name = "pre"', 'name = "pree"'
        ),
        "bad.toml",
    )
    at.text_input(key="proto-path").input(str(bad)).run()
    no_exception(at)
    errors = "\n".join(texts(at.error))
    assert "The protocol file has errors" in errors
    assert "bad.toml: stages[0].name: must be one of" in errors
    assert "stages[1].blocks[0].epochs: must be >= 1, got 0" in errors
    assert button(at, "Create the study").disabled

    broken = write_protocol(tmp_path, "name = [unclosed", "broken.toml")
    at.text_input(key="proto-path").input(str(broken)).run()
    assert any("invalid TOML" in e for e in texts(at.error))
    at.text_input(key="proto-path").input(str(tmp_path / "missing.toml")).run()
    assert any("protocol file not found" in e for e in texts(at.error))
    with Store.open(data) as store:
        assert store.list_studies() == []

    good = write_protocol(tmp_path)
    at.text_input(key="proto-path").input(str(good)).run()
    assert not at.error
    at.text_input(key="new-study-name").input("pilot-1")
    at.text_input(key="new-study-seed").input("x")
    button(at, "Create the study").click().run()
    assert any("seed must be a whole number" in e for e in texts(at.error))
    at.text_input(key="new-study-seed").input("7")
    button(at, "Create the study").click().run()
    no_exception(at)
    assert any("Created study 'pilot-1'" in s for s in texts(at.success))
    with Store.open(data) as store:
        (study,) = store.list_studies()
        assert (study["name"], study["seed"]) == ("pilot-1", 7)
        assert [s["code"] for s in store.list_subjects("pilot-1")] == ["S00"]
    assert at.selectbox(key="study-pick").value == "pilot-1"

    # a shipped protocol, by name
    at.radio(key="proto-src").set_value("shipped").run()
    at.selectbox(key="proto-shipped").set_value("quick").run()
    at.text_input(key="new-study-name").input("")
    at.text_input(key="new-study-seed").input("")
    button(at, "Create the study").click().run()
    no_exception(at)
    with Store.open(data) as store:
        assert [s["name"] for s in store.list_studies()] == ["pilot-1", "quick"]


def test_missing_data_directory_can_be_created(tmp_path, monkeypatch):
    missing = tmp_path / "new" / "data"
    at = app(missing, monkeypatch, "app_pages/settings.py")
    no_exception(at)
    assert any("does not exist" in e for e in texts(at.error))
    button(at, f"Create {missing}").click().run()
    no_exception(at)
    assert missing.is_dir()
    at.switch_page("app_pages/session.py").run()
    no_exception(at)
    assert "First start: set the experimenter PIN" in texts(at.subheader)

    # another directory, typed: a file is refused
    (tmp_path / "a-file").write_text("x")
    at.switch_page("app_pages/settings.py").run()
    at.text_input(key="data-dir-input").input(str(tmp_path / "a-file")).run()
    assert any("is a file, not a directory" in e for e in texts(at.error))


def test_change_pin_needs_the_current_one(tmp_path, monkeypatch):
    data = new_data_dir(tmp_path)
    at = app(data, monkeypatch, "app_pages/settings.py")
    at.text_input(key="pin-old").input("1111")
    at.text_input(key="pin-new-a").input("13579")
    at.text_input(key="pin-new-b").input("13579")
    button(at, "Change the PIN").click().run()
    assert any("Wrong PIN" in e for e in texts(at.error))
    assert check_pin(data, PIN)
    at.text_input(key="pin-old").input(PIN)
    at.text_input(key="pin-new-a").input("13579")
    at.text_input(key="pin-new-b").input("13579")
    button(at, "Change the PIN").click().run()
    no_exception(at)
    assert check_pin(data, "13579") and not check_pin(data, PIN)


def test_emulated_rig_check(tmp_path, monkeypatch):
    import time

    data = new_data_dir(tmp_path)
    at = app(data, monkeypatch, "app_pages/settings.py")
    button(at, "Check the devices").click().run()
    t0 = time.monotonic()
    while any("Checking the devices" in i for i in texts(at.info)) and time.monotonic() - t0 < 90:
        time.sleep(0.5)
        at.run()
    no_exception(at)
    said = texts(at.success) + texts(at.error)
    assert any("emulated rig:" in s or "exited with" in s for s in said), said


def test_default_data_directory_is_created(tmp_path, monkeypatch):
    from app_kit import APP
    from streamlit.testing.v1 import AppTest

    monkeypatch.delenv("TAHSC_DATA", raising=False)
    monkeypatch.chdir(tmp_path)
    at = AppTest.from_file(APP, default_timeout=60).run()
    no_exception(at)
    assert (tmp_path / "data").is_dir()
    assert "First start: set the experimenter PIN" in texts(at.subheader)
