title: "Absolute Camera Pose Regression, from Quaternions to Attention"
author: "The apr_small course team"
copyright: "2026"
logo: ""
only_build_toc_files: true
# chapters/*.ipynb: the notebooks jupytext pairs with the chapters (jupytext.toml); the .md is the source
exclude_patterns: [_build, .venv, "**.ipynb_checkpoints", ".*", "**/.*", README.md, tests, apr_small, "chapters/*.ipynb"]

execute:
  # `make book` first executes every chapter, two at a time, into this jupyter-cache
  # (`python -m apr_small.booktools.run_chapter --all --jobs 2 --jupyter-cache _build/.jupyter_cache`),
  # after emptying it: outputs can never be stale after apr_small changes. The build then
  # renders the cached outputs; a chapter missing from the cache is executed here.
  execute_notebooks: cache
  cache: _build/.jupyter_cache
  # A cell that runs longer than this is an error (raise_on_error), never a silent skip; the same
  # limit as run_chapter.CELL_TIMEOUT_S (a slow day took chapter 8's headline cell past 900 s).
  timeout: 1800
  allow_errors: false
  stderr_output: show

parse:
  myst_enable_extensions:
    - amsmath
    - dollarmath
    - colon_fence
    - deflist
    - substitution

bibtex_bibfiles:
  - book/references.bib

html:
  # _static/wide_content.css (wide tables and code scroll sideways) is loaded without being
  # named here: Jupyter Book 1.x adds every .css file of the book's _static/ folder to
  # html_css_files, so naming it in sphinx.config would load it twice.
  use_repository_button: false
  use_issues_button: false
  home_page_in_navbar: true

launch_buttons:
  notebook_interface: classic

latex:
  latex_documents:
    targetname: apr_course.tex

sphinx:
  extra_extensions:
    - sphinx_exercise
    - sphinx_proof
    - sphinx-mathjax-offline
    # the build report's table of this build's training runs
    - apr_small.booktools.sphinx.runs
    # per-chapter numbers: Exercise 8.4, Eq. (8.3), Theorem 5.1 (the chapter is the file's NN_ prefix)
    - apr_small.booktools.numbering
    # book/api.md: the API reference, one page per module, generated from the docstrings
    - sphinx.ext.autodoc
    - sphinx.ext.autosummary
    # code mentions in the chapters (`fit`, `protocols.standard_fit()`) link to the API reference
    - apr_small.booktools.sphinx.apilinks
  config:
    # autosummary writes the module pages into book/api/ (git-ignored) at each build, from
    # book/_templates/autosummary/module.rst; apr_small.booktools.sphinx.apilinks keeps them in the build
    # although they are not in _toc.yml (only_build_toc_files).
    autosummary_generate: true
    # what the API reference leaves out, by rule: the book's machinery and the exercises' checkers
    apilinks_undocumented: [apr_small.booktools, apr_small.exercises]
    templates_path: ["book/_templates"]
    autodoc_member_order: bysource
    # a method without its own docstring (forward) is not documented with torch's text
    autodoc_inherit_docstrings: false
    # External types in signatures (torch, numpy, pathlib, ...) have no target offline (no
    # intersphinx): nitpicky mode must not report them. Our own names must all resolve.
    nitpick_ignore_regex:
      - ["py:.*", "^(?!apr_small\\.).*\\..*"]
      # private base classes (show-inheritance) and type variables are not documented
      - ["py:class", "^apr_small\\.(\\w+\\.)*(_\\w+|T)$"]
    nb_execution_raise_on_error: true
    # No widget scripts from CDNs: the book must work offline; each widget has a static figure beside it.
    nb_ipywidgets_js: {}
    # Markdown outputs (result tables from apr_small.course.report) are parsed as MyST, which has tables.
    nb_render_markdown_format: myst
    nb_execution_show_tb: true
    bibtex_reference_style: author_year
    bibtex_default_style: plain
    hide_solutions: false
    numfig: true
    # MathJax is copied into _static by sphinx-mathjax-offline: the book renders offline.
    mathjax_path: mathjax/tex-chtml.js
    math_numfig: true
    math_eqref_format: "Eq. ({number})"
    # etoc.toctree: the toctrees that autosummary puts into book/api.md and the package pages
    # (their module pages, not in _toc.yml) are intended
    suppress_warnings: ["mystnb.unknown_mime_type", "etoc.toctree"]
    html_show_copyright: true
    mathjax3_config:
      tex:
        macros:
          R: "\\mathbb{R}"
          SO: "\\mathrm{SO}"
          SE: "\\mathrm{SE}"
          so: "\\mathfrak{so}"
