# featherfall — the two commands a newcomer needs: `make demo` and `make test`.
VENV   := .venv
PY     := $(VENV)/bin/python
OUT    ?= out/demo
PYTEST_ARGS ?=

.PHONY: setup demo test test-all bench bench-setup databases clean

setup:
	@bash scripts/setup.sh

demo: setup
	@mkdir -p $(OUT)
	$(VENV)/bin/featherfall build-db --preset tiny --out $(OUT)/tiny.npz --workers 2
	$(VENV)/bin/featherfall db-info $(OUT)/tiny.npz
	$(VENV)/bin/featherfall plot-db $(OUT)/tiny.npz --out $(OUT)/trajectories.png
	@for s in two_constraints helix maze; do \
	  $(VENV)/bin/featherfall plan scenes/$$s.toml --out $(OUT)/$$s || exit $$?; done
	@echo
	@echo "demo outputs:"
	@echo "  tiny database:          $(OUT)/tiny.npz  (featherfall db-info $(OUT)/tiny.npz --json)"
	@echo "  traced trajectories:    $(OUT)/trajectories.png  (red = vortex, blue = laminar)"
	@for s in two_constraints helix maze; do \
	  echo "  planned $$s: $(OUT)/$$s/plan.png  $(OUT)/$$s/plan.npz  $(OUT)/$$s/report.json"; done

test: setup
	@bash scripts/setup_node_tools.sh
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-all: setup
	@bash scripts/setup_node_tools.sh
	$(PY) -m pytest -q -m "" $(PYTEST_ARGS)

bench-setup: setup
	$(PY) -m pip install -q --disable-pip-version-check -r benchmarks/requirements-bench.txt

bench: bench-setup
	@$(PY) benchmarks/run_all.py

# Rebuild the databases shipped inside the package (about 5 minutes each on 2 cores).
databases: setup
	$(VENV)/bin/featherfall build-db --preset default --style feather --out src/featherfall/data/feather-default.npz
	$(VENV)/bin/featherfall build-db --preset default --style leaf --out src/featherfall/data/leaf-default.npz

clean:
	rm -rf out .pytest_cache
