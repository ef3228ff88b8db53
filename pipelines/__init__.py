"""The main jobs on LaMAR-format scenes, each a `python -m pipelines.<name>` CLI."""
import gcsa_hloc  # first, before torch loads: it sets torch's CPU allocator up

__version__ = gcsa_hloc.__version__
