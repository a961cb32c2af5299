"""The book's machinery: chapter execution, HTML checks, Sphinx extensions, the student edition
and grading. ``import apr_small`` never imports this package, nor Sphinx, nbgrader or Jupyter.
"""
