"""The tiny protocol the engine and study tests run: the paper's four stages with one or two
epochs each, short demos."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PG_ADMIN_URL = os.environ.get("TAHSC_TEST_PG_URL")
"""A PostgreSQL server where the tests may create and drop scratch databases (`.ci/run` and
`make test-postgres` start a throwaway one: `.ci/postgres.sh`); unset, the PostgreSQL tests skip
(`needs_postgres`; conftest.py's `pg_url` fixture gives a fresh database on it)."""

KEY = ["subject", "stage", "block", "epoch", "phase", "episode"]
"""The columns that identify an episode slot."""

Block = tuple[str, int, int]
"""A block of a test protocol: (condition, epochs, test_every); test_every 0: a test block,
else a training block testing every that many epochs."""
Stage = tuple[str, str | None, tuple[Block, ...]]
"""A stage of a test protocol: (name, order or None, blocks)."""

PAPER_STAGES: tuple[Stage, ...] = (
    ("pre", "counterbalanced", (("none", 1, 0), ("policy-zero", 1, 0))),
    ("training", None, (("own", 2, 2),)),
    ("post", "counterbalanced", (("none", 1, 0), ("own", 1, 0))),
)
"""The paper's four stages (with familiarization) in miniature."""
PERSONALIZATION_STAGES: tuple[Stage, ...] = (
    ("training", None, (("own", 1, 1),)),
    ("post", "counterbalanced", (("none", 1, 0), ("policy-zero", 1, 0), ("own", 1, 0))),
)
"""The personalization design in miniature: training, then a post-test of all three conditions."""
TRAINING_ONLY: tuple[Stage, ...] = (("training", None, (("own", 1, 1),)),)


def protocol_toml(
    name: str,
    seed: int,
    *,
    stages: tuple[Stage, ...] = PAPER_STAGES,
    fam_epochs: int = 1,
    demos_per_direction: int = 3,
    calibration_episodes: int = 2,
    policy_zero_seeds: int | None = None,
    spread: float | None = None,
    primary: str | None = None,
    small_networks: bool = False,
    max_repeats: int | None = None,
    duration_scale: float = 0.5,
) -> str:
    """The TOML text of a small test protocol (docs/protocol.md): the one builder of the tests'
    protocols. Episodes at `duration_scale` of the simulator's duration; `small_networks`: 32x32 networks and
    batches of 16 (fast training)."""
    lines = [
        f'name = "{name}"',
        f"seed = {seed}",
        "[familiarization]",
        f"epochs = {fam_epochs}",
        f"demos_per_direction = {demos_per_direction}",
        f"calibration_episodes = {calibration_episodes}",
    ]
    if policy_zero_seeds is not None:
        lines += ["[policy_zero]", f"seeds = {policy_zero_seeds}"]
    lines += ["[simulation]", f"duration_scale = {duration_scale}"]
    if spread is not None:
        lines.append(f"spread = {spread}")
    if primary is not None:
        lines += ["[analysis]", f'primary = "{primary}"']
    if max_repeats is not None:
        lines += ["[hyperparameters]", f"max_repeats = {max_repeats}"]
    if small_networks:
        lines += ["[hyperparameters.ddpg]", "hidden = [32, 32]", "batch_size = 16"]
    for stage, order, blocks in stages:
        lines += ["[[stages]]", f'name = "{stage}"']
        if order is not None:
            lines.append(f'order = "{order}"')
        for condition, epochs, test_every in blocks:
            lines += ["  [[stages.blocks]]", f'  condition = "{condition}"']
            if test_every:
                lines.append("  train = true")
            lines.append(f"  epochs = {epochs}")
            if test_every:
                lines.append(f"  test_every = {test_every}")
    return "\n".join(lines) + "\n"


def tiny_protocol(seed: int) -> str:
    """The tiny protocol (the paper's four stages, one or two epochs each, short demos) with the
    given study seed."""
    return protocol_toml("tiny", seed)


def rig_micro_protocol(name: str, seed: int, fam_epochs: int = 1, max_repeats: int | None = None) -> str:
    """The real-time rig tests' protocol: familiarization (1 demo per direction, 1 calibration
    episode), then one training epoch and its testing epoch, with small networks."""
    return protocol_toml(
        name,
        seed,
        stages=TRAINING_ONLY,
        fam_epochs=fam_epochs,
        demos_per_direction=1,
        calibration_episodes=1,
        small_networks=True,
        max_repeats=max_repeats,
    )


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
    r = subprocess.run(
        [sys.executable, "-c", CHILD, str(data), mode, str(n)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 9, r.stderr[-3000:]
