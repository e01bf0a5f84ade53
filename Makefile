# Two set-up commands do everything on a fresh machine: `make sweep` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev

.PHONY: install test test-slow test-all table sweep sweep-nominal tune robust-gains worst identify sample-log bench bench-tune bench-tune-seeds bench-worst bench-identify report clean

# The venv is rebuilt when pyproject.toml changes (the stamp is older than it). A sweep needs
# the package and its runtime dependencies only; the test tools (the dev extra) come with the
# first make test. pip is told not to byte-compile: it compiles every installed file, one at a
# time, where a sweep imports fewer than half of them. This machine sets PYTHONDONTWRITEBYTECODE,
# so no import would cache a .pyc and every process would compile its imports again (6.6 s
# against 2.9 s to import a sweep's modules); the recipes below unset it, so that each module
# is compiled once, by the first process that imports it (7.7 s for that first import, against
# 7.7 s for compileall over the venv and 2.7 s for the import after it: benchmarks/RESULTS.md,
# session 48). The venv's pip comes from the system's pip (--python needs pip 22.3; ensurepip
# where that fails), not from venv's slower ensurepip and an upgrade.
unexport PYTHONDONTWRITEBYTECODE
PIP_INSTALL := $(BIN)/python -m pip install -q --no-compile

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv --without-pip $(VENV)
	$(PY) -m pip --python $(BIN)/python install -q --no-compile --upgrade pip || $(BIN)/python -m ensurepip --upgrade
	$(PIP_INSTALL) -e .
	touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(PIP_INSTALL) -e '.[dev]'
	touch $(DEV_STAMP)

install: $(DEV_STAMP)

# Two workers (pytest-xdist), one test file each at a time: most of the suite's time is XLA
# compiling, which is single-threaded, so the two cores compile side by side.
# The checks marked slow (the longest end-to-end ones: killed, interrupted and distributed sweeps,
# whole tuning runs and their reruns, second-order and reverse-mode programs, opt-in options'
# own programs, the reference solver's self-check) are left to `make test-slow`, so that each
# of the two comes close to 6 minutes here: 290 s and 286 s of pytest on 2026-12-20, 363 s and
# 404 s in a slower phase an hour and a half later (make test was 391 to 419 s that morning
# before eight checks moved there), 533 s and 479 s, then 352 s and 371 s, then 341 s and 591 s, from fresh clones on
# 2026-12-21, 397 s and 388 s on a quiet 2026-12-22, then 256 s, 354 s and 356 s later that day; since session 28 219 s to 265 s from every fresh clone (235 s in session 31, 287 s in session 32 with the accuracy check's deep references); .ci/run runs both, `make test-all` both in one session.
test: $(DEV_STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m "not slow"

test-slow: $(DEV_STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m slow

test-all: $(DEV_STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile

# The default sweep: sweeps/monte_carlo.toml into results/monte_carlo/ (resumes if interrupted).
sweep: $(STAMP)
	$(BIN)/ehss sweep sweeps/monte_carlo.toml

# The same Monte Carlo with the nominal-plant gain set, for the report's comparison.
sweep-nominal: $(STAMP)
	$(BIN)/ehss sweep sweeps/monte_carlo.toml --gains nominal --out results/monte_carlo_nominal

# The shipped default gains (ehss_jax/data/robust_gains.json): each controller tuned by one
# procedure over the Monte Carlo box (sweeps/robust_*.toml) with method gradient and with
# nelder-mead at the same budget. The gains shipped now are scored on the same spec and engine
# (--method none) and listed first: per controller the lowest validation loss is kept, with the
# provenance of every candidate, and a rerun replaces a shipped design only where it validates
# better (a rerun on another engine revision or machine can take another path and come out
# worse: benchmarks/RESULTS.md, session 35). BSC runs before w/FC, whose candidate starts are
# BSC's designs. About 13 minutes on 2 cores (13 min 4 s on 2026-12-15); reproducible bit for bit
# on one machine (the budget counts evaluations; another CPU can round a gradient otherwise and
# take another path: RESULTS, session 18).
robust-gains: $(STAMP)
	for c in pid bsc wfc; do for m in gradient nelder-mead; do \
		$(BIN)/ehss tune sweeps/robust_$$c.toml --quiet --method $$m --out results/robust/robust_$$c/$$m || exit 1; \
	done; \
	$(BIN)/ehss tune sweeps/robust_$$c.toml --quiet --method none --gains robust --out results/robust/shipped/robust_$$c || exit 1; \
	done
	$(BIN)/ehss merge-gains --pick validation $(foreach c,pid bsc wfc,results/robust/shipped/robust_$(c)/gains.json \
		$(foreach m,gradient nelder-mead,results/robust/robust_$(c)/$(m)/gains.json)) \
		--out ehss_jax/data/robust_gains.json \
		--note "make robust-gains: ehss tune sweeps/robust_{pid,bsc,wfc}.toml --method gradient|nelder-mead, and the gains shipped before scored by --method none; the lowest validation loss kept (the shipped one on a tie)"

# Tune all three controllers by the same procedure, then Table 2 with the tuned gains.
TUNED := results/tune/tune_pid/gains.json results/tune/tune_bsc/gains.json results/tune/tune_wfc/gains.json
tune: $(STAMP)
	for c in pid bsc wfc; do $(BIN)/ehss tune sweeps/tune_$$c.toml --quiet || exit 1; done
	$(BIN)/ehss table $(foreach g,$(TUNED),--gains $(g)) --out results/table2_tuned.parquet

# Worst-case plant search over the default sweep's box: gradient ascent of each controller's
# RMSE, starting from the Monte Carlo's worst rows and quasi-random plants, every found plant
# re-simulated (results/worst/monte_carlo/; about 2.5 minutes here). Redone when the sweep changes.
WORST := results/worst/monte_carlo/summary.json
$(WORST): results/monte_carlo/_manifest.json
	$(BIN)/ehss worst sweeps/monte_carlo.toml --dataset results/monte_carlo --out results/worst/monte_carlo

results/monte_carlo/_manifest.json: | $(STAMP)
	$(BIN)/ehss sweep sweeps/monte_carlo.toml --quiet

worst: $(STAMP) $(WORST)

# Identification on the shipped rig log (sweeps/sample_log.parquet, truth in sweeps/sample_log_truth.json):
# identify -> tune each controller robustly over the identified box -> Table 2 on the identified plant
# with the tuned gains. Outputs in results/identify/sample_log/ (about 10 minutes here, most of it tuning).
IDENT := results/identify/sample_log
identify: $(STAMP)
	$(BIN)/ehss identify sweeps/sample_log.parquet --out $(IDENT)
	for c in pid bsc wfc; do $(BIN)/ehss tune $(IDENT)/identified_tune_$$c.toml --quiet --out $(IDENT)/tune_$$c || exit 1; done
	$(BIN)/ehss table --set @$(IDENT)/identified.json $(foreach c,pid bsc wfc,--gains $(IDENT)/tune_$(c)/gains.json) \
		--out $(IDENT)/table2.parquet

# Regenerate the shipped sample log from its documented truth (the tests check it is reproduced).
sample-log: $(STAMP)
	$(BIN)/ehss synth-log --set @sweeps/sample_log_truth.json --seed 2026 --out sweeps/sample_log.parquet

# the robust-gains tuning runs, where make robust-gains has left them (the report then compares their methods)
ROBUST_RUNS = $(patsubst %/summary.json,%,$(wildcard results/robust/robust_*/*/summary.json))
# and the identification of the sample log, where make identify has left it
IDENT_RUNS = $(patsubst %/identified.json,%,$(wildcard $(IDENT)/identified.json))

# The report on the default datasets; each is produced first if missing (sweeps resume, so a
# finished one costs nothing).
# Table 2 and the tracking figures come from the paper_table2 datasets (default and tuned gains):
# the report itself simulates nothing.
report: $(STAMP)
	$(BIN)/ehss sweep sweeps/monte_carlo.toml --quiet
	$(BIN)/ehss sweep sweeps/monte_carlo.toml --quiet --gains nominal --out results/monte_carlo_nominal
	$(BIN)/ehss sweep sweeps/robustness_map.toml --quiet
	$(BIN)/ehss sweep sweeps/paper_table2.toml --quiet
	test -f results/tune/tune_wfc/gains.json || $(MAKE) tune
	$(BIN)/ehss sweep sweeps/paper_table2.toml --quiet $(foreach g,$(TUNED),--gains $(g)) --out results/paper_table2_tuned
	$(BIN)/ehss sweep sweeps/paper_table2.toml --quiet --gains nominal --out results/paper_table2_nominal
	$(MAKE) worst
	$(BIN)/ehss report results/paper_table2 results/paper_table2_nominal results/paper_table2_tuned \
		results/monte_carlo results/monte_carlo_nominal results/robustness_map \
		results/tune/tune_pid results/tune/tune_bsc results/tune/tune_wfc $(ROBUST_RUNS) results/worst/monte_carlo $(IDENT_RUNS) \
		--out results/report

# Throughput against numpy and scipy, side by side (figures appended to benchmarks/RESULTS.md).
bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py

bench-tune: $(STAMP)
	$(BIN)/python benchmarks/tune_compare.py

# The gradient method against Nelder-Mead on four seeds of tune_pid and tune_wfc (about 20
# minutes): one seed's verdict flips between runs of a wall-time budget, the mean's does not.
bench-tune-seeds: $(STAMP)
	$(BIN)/python benchmarks/tune_seeds.py sweeps/tune_pid.toml sweeps/tune_wfc.toml --seeds 4,11,12,13 --methods gradient,nelder-mead

# found against sampled worst cases, with each set of sensitivity windows (about 12 minutes)
bench-worst: $(STAMP) results/monte_carlo/_manifest.json
	$(BIN)/python benchmarks/worst_compare.py

# Identification: calibration of the standard errors on 24 synthetic logs (about 20 minutes), then the
# speed on the sample log (also part of make bench).
bench-identify: $(STAMP)
	$(BIN)/python benchmarks/identify_calibration.py --n 24
	$(BIN)/python benchmarks/bench.py --identify-only

table: $(STAMP)
	$(BIN)/ehss table --out results/table2.parquet

clean:
	rm -rf $(VENV) build *.egg-info
