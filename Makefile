# The two commands of the README's quick start: `make demo` and `make test`.
VENV ?= .venv
EXAMPLE := examples/data/part_scan.laz

.PHONY: setup demo test check example

setup:
	bash scripts/setup.sh $(VENV) editable

demo: setup
	mkdir -p out
	$(VENV)/bin/pcstream info $(EXAMPLE)
	$(VENV)/bin/pcstream run $(EXAMPLE) -o out/part_scan_dense.laz --report out/run.json
	$(VENV)/bin/pcstream info out/part_scan_dense.laz

test:
	bash scripts/test.sh

check:
	$(VENV)/bin/pytest -x -q

example: setup
	$(VENV)/bin/python examples/make_example.py $(EXAMPLE)
