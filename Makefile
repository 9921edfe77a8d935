# Everyday commands. The README's two set-up commands are `make serve` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install serve demo lint test fuzz bench plots sanitize vendor mutate clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# Installed once (editable: code changes need no reinstall); again only when the
# packaging or the C kernels change.
$(VENV)/.installed: $(BIN)/python pyproject.toml setup.py control_worker/_kernels.c
	$(BIN)/pip install -e '.[test]'
	touch $@

install: $(VENV)/.installed

serve: install
	$(BIN)/lbcb-om serve

demo: install
	$(BIN)/lbcb-om demo

# The layers (import-linter contracts in pyproject.toml) and no issue number cited in a
# tracked file (tests/test_no_issue_numbers.py): CI runs this before the tests.
lint: install
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q -p no:randomly -p no:cacheprovider tests/test_no_issue_numbers.py

# In parallel (pytest-xdist, TEST_WORKERS processes; docs/architecture.md's Testing section
# has the figures that chose the count) and in a random order (pytest-randomly): a module,
# or a directory of tests sharing servers (tests/conftest.py), runs whole on one worker.
# TEST_SEED repeats an order; the seed in use is printed first. --durations: the slowest
# tests, so that CI's budget is watched where it goes. The wall-clock assertions
# (@pytest.mark.timing) run in a step of their own, after the rest and serially, so that
# a loaded machine's failure shows as a timing failure. That step is a subset: with no
# timing test in the tree pytest exits 5 ("no tests ran"), which passes; the main step
# has no such exemption, and tests/conftest.py fails a whole-tree run that collects
# fewer than COLLECTION_FLOOR tests.
# The storage and API suites run a second time on a real PostgreSQL server (a lab's shared
# database: tests/database_choice.py), each test on a new database; what only a SQLite file
# has (WAL, its pragmas, its file) is marked sqlite_only and left out there.
POSTGRES_SUITES := $(addprefix tests/backend/,test_migrations.py test_services.py test_sample_archive_runs.py \
    test_station_archive.py test_archive_notebook.py test_api_routes.py test_api_errors.py test_api_auth_matrix.py \
    test_invitations.py test_users_admin.py test_configuration_import.py test_control_handover.py \
    test_events_visibility.py test_stiffness_record.py test_hybrid_resume.py test_run_exports.py)
TEST_WORKERS ?= 3
test: install
	@seed=$${TEST_SEED:-$$(od -An -N4 -tu4 /dev/urandom | tr -d ' ')}; \
	    echo "random order seed $$seed (TEST_SEED=$$seed make test repeats it)"; \
	    $(BIN)/python -m pytest -q --durations=30 -m "not timing" -n $(TEST_WORKERS) --dist loadgroup \
	        -p randomly --randomly-seed=$$seed
	LBCB_OM_TEST_DATABASE=postgresql $(BIN)/python -m pytest -q -m "not timing and not sqlite_only" \
	    -n $(TEST_WORKERS) --dist loadgroup -p randomly $(POSTGRES_SUITES)
	$(BIN)/python -m pytest -q -m timing -p no:randomly; status=$$?; [ $$status -eq 5 ] && exit 0 || exit $$status

# The stateful safety fuzzer at length (docs/safety.md): FUZZ_COMMANDS on each of FUZZ_SEEDS
# (make test runs 10,000 on seed 0). About 3.5 ms a command on one core: ~12 min as set.
FUZZ_COMMANDS ?= 25000
FUZZ_SEEDS ?= 100,101,102,103,104,105,106,107
# The station's fuzzer (two boxes of one station, tests/control_worker/station_fuzzer.py):
# make test runs 2,000 commands on seed 0; about twice a box's cost per command.
STATION_FUZZ_COMMANDS ?= 10000
fuzz: install
	LBCB_OM_FUZZ_COMMANDS=$(FUZZ_COMMANDS) LBCB_OM_FUZZ_SEEDS=$(FUZZ_SEEDS) \
	LBCB_OM_STATION_FUZZ_COMMANDS=$(STATION_FUZZ_COMMANDS) \
	    $(BIN)/python -m pytest -q tests/control_worker/test_safety_fuzz.py tests/control_worker/test_station_fuzz.py \
	    -k no_command_sequence

bench: install
	$(BIN)/lbcb-om bench

plots: install
	PYTHONPATH=. $(BIN)/python tools/plot_mixed_mode.py

sanitize: install
	tools/sanitize_kernels.sh

# Mutation testing of the safety-critical modules ([tool.mutmut] in pyproject.toml lists
# them and their tests; docs/mutation-testing.md the scores and survivors). Slow (an
# hour and a half on two free cores): not part of `make test` or CI. MUTATE_JOBS parallel
# mutants; MUTANTS a name glob: 'control_worker.limits.*' for one module,
# 'control_worker.*__mutmut_*[05]' for the one-in-five sample docs/mutation-testing.md scores.
MUTATE_JOBS ?= 1
MUTANTS ?=
$(VENV)/.mutation-installed: $(VENV)/.installed
	$(BIN)/pip install -e '.[test,mutation]'
	touch $@

mutate: $(VENV)/.mutation-installed
	$(BIN)/mutmut run --max-children $(MUTATE_JOBS) $(if $(MUTANTS),'$(MUTANTS)')
	$(BIN)/mutmut results --all true | awk -F': ' '$$2 != "not checked" { m = $$1; sub(/^ +/, "", m); \
	    sub(/\.x(_|ǁ).*/, "", m); total[m]++; if ($$2 == "killed" || $$2 == "timeout") killed[m]++ } \
	    END { for (m in total) printf "%-40s %5d / %5d killed (%.1f %%)\n", m, killed[m], total[m], \
	    100 * killed[m] / total[m] }' | sort
	$(BIN)/mutmut results --all true | grep -v -e ': killed$$' -e ': timeout$$' -e ': not checked$$' || true

# The browser's third-party files (uPlot) from the npm registry into frontend/vendor/ (committed).
vendor:
	tools/vendor.sh

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
