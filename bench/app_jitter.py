"""The real-time loop's jitter while the app's Session page is open: Subject 0's first blocks on the
emulated rig (simulated user + pty Dobot + the loop at 100 Hz in its own thread), started from the
Session page in Streamlit's AppTest, with the page re-run every `refresh_s` seconds while the
blocks run (a whole-page re-run: more work than the browser's one-second fragment refresh, so an
upper bound on what an open page costs). The loop's own statistics of every episode are read back
from the store (`EpisodeResult.info`: loop_jitter_p99_ms, loop_overruns, ...).

`python -m bench.app_jitter` prints one line per refresh interval (none, 1 s as the page's live
view, 0.25 s); `make bench` runs it (`BENCH_SKIP=app` skips it)."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _episode_stats(data: Path) -> dict[str, Any]:
    from tahsc.subjects import Store
    from tahsc.subjects.tables import episodes_table

    with Store.open(data) as store:
        eps = episodes_table(store, "rigapp")
        infos = [store.get_episode(int(i))["info"] for i in eps.episode_id]
    infos = [i for i in infos if "loop_jitter_p99_ms" in i]
    if not infos:
        return {"episodes": 0}
    return {
        "episodes": len(infos),
        "p99_ms_worst": float(max(i["loop_jitter_p99_ms"] for i in infos)),
        "p99_ms_median": float(np.median([i["loop_jitter_p99_ms"] for i in infos])),
        "max_ms": float(max(i["loop_jitter_max_ms"] for i in infos)),
        "overruns": int(sum(i["loop_overruns"] for i in infos)),
        "ticks": int(sum(i.get("loop_ticks", 0) for i in infos)),
        "outcomes": sorted(set(eps.outcome)),
    }


def run_with_page(refresh_s: float | None, blocks: int = 2, timeout_s: float = 240.0) -> dict[str, Any]:
    """Subject 0's first `blocks` blocks on the emulated rig from the Session page, re-running the
    page every `refresh_s` s (None: about every 10 s, only to see the block end). Uses the tests'
    protocol and app helpers (tests/protocol_kit.py, tests/app_kit.py)."""
    import pytest
    import torch

    sys.path.insert(0, str(ROOT / "tests"))
    from app_kit import PIN, button, no_exception, start_label
    from protocol_kit import rig_micro_protocol
    from streamlit.testing.v1 import AppTest

    from tahsc.protocol.study import create_simulated_study
    from tahsc.study.pin import set_pin

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d, pytest.MonkeyPatch.context() as mp:
        path = Path(d) / "rigapp.toml"
        path.write_text(rig_micro_protocol("rigapp", 5, fam_epochs=2, max_repeats=2))
        data = Path(d) / "data"
        create_simulated_study(data, path, 0)
        set_pin(data, PIN)
        mp.setenv("TAHSC_DATA", str(data))
        at = AppTest.from_file(str(ROOT / "study" / "app.py"), default_timeout=60)
        at.run()
        at.selectbox(key="session-subject").set_value("S00").run()
        at.radio(key="session-rig").set_value("emulated").run()
        at.toggle(key="auto-S00").set_value(True).run()
        no_exception(at)
        renders, t0 = 0, time.monotonic()
        for _ in range(blocks):
            label = start_label(at)
            if label is None:
                break
            button(at, label).click().run()
            no_exception(at)
            while True:
                time.sleep(refresh_s if refresh_s is not None else 1.0)
                if refresh_s is not None or int(time.monotonic() - t0) % 10 == 0:
                    at.run()
                    renders += 1
                    no_exception(at)
                if start_label(at) is not None or any("finished" in s.value for s in at.success):
                    break
                if time.monotonic() - t0 > timeout_s:
                    raise RuntimeError(f"the blocks did not end within {timeout_s} s")
        wall = time.monotonic() - t0
        out = _episode_stats(data)
    out.update({"refresh_s": refresh_s, "renders": renders, "wall_s": round(wall, 1)})
    return out


def page_jitter(refreshes: tuple[str, ...] = ("none", "1.0", "0.25")) -> list[dict[str, Any]]:
    """`run_with_page` for each refresh interval ("none", or seconds), each in its own process
    (the app's runner and its open rig live as long as the process)."""
    import json
    import subprocess

    out: list[dict[str, Any]] = []
    for refresh in refreshes:
        p = subprocess.run(
            [sys.executable, "-m", "bench.app_jitter", "--one", refresh],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=600,
        )
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        if p.returncode != 0 or not lines:
            out.append({"refresh_s": refresh, "error": (p.stderr.strip().splitlines() or ["?"])[-1]})
            continue
        r = json.loads(lines[-1][len("RESULT ") :])
        out.append({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
    return out


def main(argv: list[str] | None = None) -> int:
    import json

    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--one":
        refresh = None if argv[1] == "none" else float(argv[1])
        print("RESULT " + json.dumps(run_with_page(refresh)))
        return 0
    for r in page_jitter():
        print(r, "(target p99 < 1 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
