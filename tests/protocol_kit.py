"""The tiny protocol the engine and study tests run: the paper's four stages with one or two
epochs each, short demos."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

KEY = ["subject", "stage", "block", "epoch", "phase", "episode"]
"""The columns that identify an episode slot."""

_TINY = """
name = "tiny"
seed = {seed}
[familiarization]
epochs = 1
demos_per_direction = 3
calibration_episodes = 2
[simulation]
duration_scale = 0.5
[[stages]]
name = "pre"
order = "counterbalanced"
  [[stages.blocks]]
  condition = "none"
  epochs = 1
  [[stages.blocks]]
  condition = "policy-zero"
  epochs = 1
[[stages]]
name = "training"
  [[stages.blocks]]
  condition = "own"
  train = true
  epochs = 2
  test_every = 2
[[stages]]
name = "post"
order = "counterbalanced"
  [[stages.blocks]]
  condition = "none"
  epochs = 1
  [[stages.blocks]]
  condition = "own"
  epochs = 1
"""


def tiny_protocol(seed: int) -> str:
    """The tiny protocol's TOML text with the given study seed."""
    return _TINY.replace("{seed}", str(seed))


_RIG_MICRO = """
name = "{name}"
seed = {seed}
[familiarization]
epochs = {fam}
demos_per_direction = 1
calibration_episodes = 1
[simulation]
duration_scale = 0.5
{extra}[hyperparameters.ddpg]
hidden = [32, 32]
batch_size = 16
[[stages]]
name = "training"
  [[stages.blocks]]
  condition = "own"
  train = true
  epochs = 1
  test_every = 1
"""


def rig_micro_protocol(name: str, seed: int, fam_epochs: int = 1, max_repeats: int | None = None) -> str:
    """The real-time rig tests' protocol: familiarization (1 demo per direction, 1 calibration
    episode), then one training epoch and its testing epoch, with small networks."""
    extra = "" if max_repeats is None else f"[hyperparameters]\nmax_repeats = {max_repeats}\n"
    return (_RIG_MICRO.replace("{name}", name).replace("{seed}", str(seed))
            .replace("{fam}", str(fam_epochs)).replace("{extra}", extra))


# ---- crash safety: a child process that runs the simulated study and dies on purpose ---------
CHILD = textwrap.dedent("""
    import os, sys, torch
    torch.set_num_threads(1)
    from tahsc.subjects import Store
    from tahsc.protocol.study import make_participant, simulated_studies
    from tahsc.protocol.engine import SubjectEngine
    from tahsc.protocol.schema import parse_protocol
    data, mode, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    store = Store.open(data)
    plan = simulated_studies(data)[0]
    row = store.get_study(plan["study"])
    protocol = parse_protocol(row["protocol_toml"])
    steps = 0
    def on_step(i, sample):
        global steps
        steps += 1
        if mode == "step" and steps == n:
            os._exit(9)                      # dies mid-episode
    if mode == "commit":                     # dies after the checkpoint, before the commit
        real_add, count = store.add_episode, 0
        def add_episode(meta, samples, engine_state=None):
            global count
            if meta["phase"] == "train" and not (engine_state or {}).get("pending"):
                count += 1
                if count == n:
                    os._exit(9)
            return real_add(meta, samples, engine_state=engine_state)
        store.add_episode = add_episode
    for code in plan["subjects"]:
        e = SubjectEngine(store, plan["study"], code, make_participant(protocol, row["seed"], code))
        if e.start() != "finished":
            e.run(on_step=on_step)
    sys.exit(3)
""")


def crash(data: Path, mode: str, n: int) -> None:
    """Run the study in `data` in a child process that dies (exit 9) at control step `n` (mode
    "step") or after the `n`-th training checkpoint, before its commit (mode "commit")."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", CHILD, str(data), mode, str(n)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 9, r.stderr[-3000:]
