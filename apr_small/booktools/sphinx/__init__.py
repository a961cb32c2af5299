"""The book's Sphinx extensions: links from code mentions to the API reference (:mod:`.apilinks`)
and the build report's tables of runs and execution (:mod:`.runs`)."""
