# One-command set-up: `make book` and `make test` create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export APR_RESULTS_DIR ?= $(CURDIR)/_build/results

.PHONY: book test student grade bench clean distclean venv

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[book,test]"
	touch $(STAMP)

## Execute every chapter (APR_BUDGET=book unless set) and build the HTML into _build/html;
## then fail if a page shows TeX outside the maths (the -W build does not see it).
## Chapters execute two at a time (run_chapter --jobs 2) into an emptied jupyter-cache, which the
## build then renders (execute_notebooks: cache in _config.yml).
JOBS ?= 2
book: $(STAMP)
	rm -rf _build/.jupyter_cache
	APR_BUDGET=$${APR_BUDGET:-book} $(BIN)/python -m apr_small.booktools.run_chapter --all --jobs $(JOBS) --jupyter-cache _build/.jupyter_cache
	APR_BUDGET=$${APR_BUDGET:-book} $(BIN)/jupyter-book build . --all -W -n --keep-going
	$(BIN)/python -m apr_small.booktools.html_check _build/html

## Unit tests + every chapter executed in smoke mode.
test: $(STAMP)
	$(BIN)/python -m pytest

## Student edition (_build/student): notebooks without solutions that read well in plain Jupyter,
## the HTML book without solutions or instructor pages, and the chapters as an nbgrader course in
## $(COURSE) (source/ with solutions for you, release/ for the students). See book/instructors.md.
COURSE ?= _build/course
student: $(STAMP)
	$(BIN)/python -m apr_small.booktools.student --out _build/student --nbgrader $(COURSE)

## Autograde $(COURSE)/submitted/*/$(ASSIGNMENT) (e.g. ASSIGNMENT=01_rotations): student code runs
## with APR_BUDGET=smoke and a time limit per notebook; writes feedback and prints the scores.
grade: $(STAMP)
	@test -n "$(ASSIGNMENT)" || { echo "usage: make grade ASSIGNMENT=01_rotations [COURSE=$(COURSE)]"; exit 2; }
	$(BIN)/python -m apr_small.booktools.student.grading $(COURSE) $(ASSIGNMENT)

bench: $(STAMP)
	$(BIN)/python -m apr_small.course.bench

clean:
	rm -rf _build

distclean: clean
	rm -rf $(VENV)
