"""An emulated session in the app (Streamlit's AppTest): Subject 0 of the tiny study through the
whole protocol on the emulated rig (the simulated user in wall time, the Dobot emulator on a pty
with the real arm's limits, the real rig's code), driven by the Session page's buttons, every
stage in the store with the emulated rig recorded."""

from __future__ import annotations

from app_kit import button, labels, new_data_dir, no_exception, session_page, start_label, texts, wait_until

from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table


def test_subject0_finishes_the_protocol_on_the_emulated_rig(tmp_path, monkeypatch):
    import torch

    torch.set_num_threads(1)
    data = new_data_dir(tmp_path)
    at = session_page(data, monkeypatch, "S00")
    at.radio(key="session-rig").set_value("emulated").run()
    no_exception(at)
    assert not any("unavailable" in w for w in texts(at.warning)), texts(at.warning)
    blocks = 0
    while not any("finished the protocol" in s for s in texts(at.success)):
        first = start_label(at)
        assert first is not None, (labels(at), texts(at.error), texts(at.info))
        button(at, first).click().run()
        no_exception(at)
        blocks += 1
        assert blocks <= 6, "more blocks than the protocol has"
        for _ in range(40):
            wait_until(
                at,
                lambda a: (
                    "Successful" in labels(a)
                    or start_label(a) is not None
                    or any("finished the protocol" in s for s in texts(a.success))
                ),
                timeout=180.0,
                what="an episode to label or the block's end",
            )
            if "Successful" not in labels(at):
                break
            button(at, "Successful").click().run()
            no_exception(at)
    with Store.open(data) as store:
        eps = episodes_table(store, "apptiny")
        session = store.list_sessions("S00", study="apptiny")[-1]
        assert store.policy_zero("apptiny") is not None
    assert session["rig"] == "emulated" and session["status"] == "finished"
    assert set(eps.stage) == {"familiarization", "training"}, sorted(set(eps.stage))  # S00's stages
    assert {"train", "test"} <= set(eps.phase[eps.stage == "training"]), sorted(set(eps.phase))
    fam = eps[eps.stage == "familiarization"]
    assert len(fam) >= 2 and set(fam.outcome) == {"successful"}  # recorded on the rig, unassisted
