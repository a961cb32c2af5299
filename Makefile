# One-command set-up: `make book` and `make test` create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export APR_RESULTS_DIR ?= $(CURDIR)/_build/results

.PHONY: book test student grade bench clean distclean venv

venv: $(STAMP)

## TORCH_INDEX: an extra package index for torch, e.g. TORCH_INDEX=https://download.pytorch.org/whl/cpu
## where the default index would serve the CUDA build of torch 2.13.0 (several GB); empty by default.
TORCH_INDEX ?=
PIP_TORCH := $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX))

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet $(PIP_TORCH) -c constraints.txt -e ".[book,test]"
	touch $(STAMP)

## Execute every chapter (APR_BUDGET=book unless set) and build the HTML into _build/html;
## then fail if a page shows TeX outside the maths (the -W build does not see it). First the speed
## index (apr_small.course.speed): the build report gives the chapters' cost in reference steps;
## after the chapters, every family's training step is timed (bench --steps) for the build report.
## Chapters execute two at a time (run_chapter --jobs 2) into an emptied jupyter-cache, which the
## build then renders (execute_notebooks: cache in _config.yml).
JOBS ?= 2
book: $(STAMP)
	rm -rf _build/.jupyter_cache
	$(BIN)/python -m apr_small.course.speed
	APR_BUDGET=$${APR_BUDGET:-book} $(BIN)/python -m apr_small.booktools.run_chapter --all --jobs $(JOBS) --jupyter-cache _build/.jupyter_cache
	APR_BUDGET=$${APR_BUDGET:-book} $(BIN)/python -m apr_small.course.bench --steps --timed-steps 8
	APR_BUDGET=$${APR_BUDGET:-book} $(BIN)/jupyter-book build . --all -W -n --keep-going
	$(BIN)/python -m apr_small.booktools.html_check _build/html

## Unit tests + every chapter executed in smoke mode.
## TEST_JOBS: test processes at once (pytest-xdist; TEST_JOBS=0 runs them in this process)
TEST_JOBS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_JOBS)

## Student edition (_build/student): notebooks without solutions that read well in plain Jupyter,
## the HTML book without solutions or instructor pages, the chapters as an nbgrader course in
## $(COURSE) (source/ with solutions for you, release/ for the students), and the package's wheel in
## _build/student/dist (students: pip install "apr_small-0.1.0-py3-none-any.whl[notebooks]"). See book/instructors.md.
COURSE ?= _build/course
student: $(STAMP)
	$(BIN)/python -m apr_small.booktools.student --out _build/student --nbgrader $(COURSE)
	$(BIN)/python -m pip wheel --quiet --no-deps --no-build-isolation -w _build/student/dist .

## Autograde $(COURSE)/submitted/*/$(ASSIGNMENT) (e.g. ASSIGNMENT=01_rotations): each submission runs
## in a bubblewrap sandbox (apt install bubblewrap) with APR_BUDGET=smoke and time limits, its checks
## are judged outside it; writes feedback and prints the scores. GRADE_FLAGS: e.g. --no-sandbox.
GRADE_FLAGS ?=
grade: $(STAMP)
	@test -n "$(ASSIGNMENT)" || { echo "usage: make grade ASSIGNMENT=01_rotations [COURSE=$(COURSE)] [GRADE_FLAGS=--no-sandbox]"; exit 2; }
	$(BIN)/python -m apr_small.booktools.student.grading $(COURSE) $(ASSIGNMENT) $(GRADE_FLAGS)

bench: $(STAMP)
	$(BIN)/python -m apr_small.course.bench --steps
	$(BIN)/python -m apr_small.course.bench

clean:
	rm -rf _build

distclean: clean
	rm -rf $(VENV)
