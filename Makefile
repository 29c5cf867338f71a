# Every target creates .venv when missing and installs the project into it.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# One torch thread: two threads stall at random on these 2-core machines.
export OMP_NUM_THREADS := 1
export MKL_NUM_THREADS := 1

.PHONY: install demo test test-postgres lint bench app clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null
	# the CPU build of torch that lies on this machine's disk, first, so nothing pulls a CUDA build
	$(BIN)/pip install torch==2.13.0
	$(BIN)/pip install -e '.[dev,postgres]'  # postgres: psycopg, for --db postgresql://...
	touch $@

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/tahsc demo --out runs/demo

# Two phases: the tests that do not depend on wall-clock timing on two worker processes (whole
# files per worker), then the `serial` ones (real-time loop, devices, browser) alone
# (tests/conftest.py). Both always run; the target fails if either did.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not serial"; a=$$?; \
	$(BIN)/python -m pytest -q -p no:xdist -m serial; b=$$?; \
	test $$a -eq 0 && test $$b -eq 0

# The PostgreSQL tests against a throwaway local server (.ci/postgres.sh: Debian's packages,
# installed when missing; 127.0.0.1 at a free port; stopped and deleted at the end, whatever the
# result). `make test` runs them too when TAHSC_TEST_PG_URL is set (as .ci/run does).
test-postgres: $(STAMP)
	@env=$$(sh .ci/postgres.sh start) || exit 1; eval "$$env"; \
	trap 'sh .ci/postgres.sh stop "$$TAHSC_TEST_PG_DIR"' EXIT; \
	$(BIN)/python -m pytest -q -p no:xdist tests/test_subjects_postgres.py tests/test_postgres_study.py

# ruff format --check, ruff check, mypy on the packages (.ci/lint; docs/development.md, "Lint")
lint: $(STAMP)
	bash .ci/lint

bench: $(STAMP)
	$(BIN)/pip install -e '.[dev,bench]' >/dev/null
	$(BIN)/python -m bench

app: $(STAMP)
	$(BIN)/streamlit run study/app.py  # listens on 127.0.0.1 (.streamlit/config.toml)

clean:
	rm -rf $(VENV) runs
