"""The main jobs on LaMAR-format scenes, each a `python -m pipelines.<name>` CLI."""
import gcsa_hloc  # first, before torch loads: a `python -m pipelines.<name>` start prepares
#                   the process there (gcsa_hloc.prepare_program)

__version__ = gcsa_hloc.__version__
