# The two commands of the README's quick start: `make demo` and `make test`.
VENV ?= .venv
EXAMPLE := examples/data/part_scan.laz

.PHONY: setup demo test check example docs

# the environment is (re)made only when it is missing or pyproject.toml changed
$(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV) editable
	touch $@

setup: $(VENV)/.installed

demo: setup
	mkdir -p out
	$(VENV)/bin/pcstream info $(EXAMPLE)
	$(VENV)/bin/pcstream run $(EXAMPLE) -o out/part_scan_dense.laz --report out/run.json
	$(VENV)/bin/pcstream info out/part_scan_dense.laz

test:
	bash scripts/test.sh

check: setup
	$(VENV)/bin/pytest -x -q

docs: setup
	$(VENV)/bin/mkdocs build --strict -d out/site

example: setup
	$(VENV)/bin/python examples/make_example.py $(EXAMPLE)
