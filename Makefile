# Two set-up commands do everything on a fresh machine: `make sweep` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test table sweep tune bench bench-tune report clean

# The venv is rebuilt when pyproject.toml changes (the stamp is older than it).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# Two workers (pytest-xdist), one test file each at a time: most of the suite's time is XLA
# compiling, which is single-threaded, so the two cores compile side by side.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile

# The default sweep: sweeps/monte_carlo.toml into results/monte_carlo/ (resumes if interrupted).
sweep: $(STAMP)
	$(BIN)/ehss sweep sweeps/monte_carlo.toml

# Tune all three controllers by the same procedure, then Table 2 with the tuned gains.
TUNED := results/tune/tune_pid/gains.json results/tune/tune_bsc/gains.json results/tune/tune_wfc/gains.json
tune: $(STAMP)
	for c in pid bsc wfc; do $(BIN)/ehss tune sweeps/tune_$$c.toml --quiet || exit 1; done
	$(BIN)/ehss table $(foreach g,$(TUNED),--gains $(g)) --out results/table2_tuned.parquet

# The report on the default datasets; each is produced first if missing (sweeps resume, so a
# finished one costs nothing).
# Table 2 and the tracking figures come from the paper_table2 datasets (default and tuned gains):
# the report itself simulates nothing.
report: $(STAMP)
	$(BIN)/ehss sweep sweeps/monte_carlo.toml --quiet
	$(BIN)/ehss sweep sweeps/robustness_map.toml --quiet
	$(BIN)/ehss sweep sweeps/paper_table2.toml --quiet
	test -f results/tune/tune_wfc/gains.json || $(MAKE) tune
	$(BIN)/ehss sweep sweeps/paper_table2.toml --quiet $(foreach g,$(TUNED),--gains $(g)) --out results/paper_table2_tuned
	$(BIN)/ehss report results/paper_table2 results/paper_table2_tuned results/monte_carlo results/robustness_map \
		results/tune/tune_pid results/tune/tune_bsc results/tune/tune_wfc --out results/report

# Throughput against numpy and scipy, side by side (figures appended to benchmarks/RESULTS.md).
bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py

bench-tune: $(STAMP)
	$(BIN)/python benchmarks/tune_compare.py

table: $(STAMP)
	$(BIN)/ehss table --out results/table2.parquet

clean:
	rm -rf $(VENV) build *.egg-info
