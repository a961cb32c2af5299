"""The course's plumbing: the protocols every chapter trains with, the standard experiment,
the results store, the tables of the comparison chapters, the command line and the benchmarks.

It builds on the science (geometry, data, models, losses, train, evaluate) and is used by
the chapters; nothing in the science imports it.
"""
